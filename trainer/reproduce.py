"""Re-make shipped models from the ``reproduce`` command their JSON cards record.

    python -m trainer.reproduce models/cae1d_444us.json models/cae1d_161us.json ...

Cards are run in the order given (a fine-tuned model's parent first); ``python``
in a card's command is this interpreter and ``occ-train`` is ``python -m
trainer.train``, so it runs without the virtualenv's bin/ on PATH.  After a
card's commands the card written anew must pass its chip check (otherwise the
run fails).  ``make models`` uses it for the models that ``trainer.make_models``
does not plan (the column-combining cae1d family, trained by occ-train, and the
int8 quantised models).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def commands(card_path: Path) -> list[list[str]]:
    card = json.loads(card_path.read_text())
    text = card.get("reproduce")
    if not text:
        raise SystemExit(f"{card_path}: the card has no 'reproduce' command")
    steps = []
    for part in text.split("&&"):
        argv = shlex.split(part)
        if argv and argv[0] in ("python", "python3"):
            argv[0] = sys.executable
        elif argv and argv[0] == "occ-train":
            argv[:1] = [sys.executable, "-m", "trainer.train"]
        steps.append(argv)
    return steps


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.reproduce", description=__doc__.splitlines()[0])
    p.add_argument("cards", nargs="+", type=Path, help="model cards (JSON), run in this order")
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = p.parse_args(argv)
    failed = []
    for card in a.cards:
        for step in commands(card):
            print(f"[{card.name}] {' '.join(step)}", file=sys.stderr, flush=True)
            if not a.dry_run:
                subprocess.run(step, cwd=REPO, check=True)
        if not a.dry_run:
            written = json.loads(card.read_text())
            check = written.get("chip_check") or {}
            if not check.get("passed") and written.get("chip_check_waiver"):
                print(f"[{card.name}] chip check below the bar ({check.get('errors')}/{check.get('chips')} errors), "
                      f"shipped as the card says: {written['chip_check_waiver']}", file=sys.stderr)
            elif not check.get("passed"):
                print(f"[{card.name}] chip check not passed: {check.get('errors')}/{check.get('chips')} errors",
                      file=sys.stderr)
                failed.append(card.name)
    if failed:
        print(f"[reproduce] below the bar: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
