"""Re-make shipped models from the ``reproduce`` command their JSON cards record.

    python -m trainer.reproduce models/cae1d_444us.json models/cae1d_161us.json ...

Cards are run in the order given (a fine-tuned model's parent first); ``python``
in a card's command is this interpreter.  ``make models`` uses it for the models
that ``trainer.make_models`` does not plan (the column-combining cae1d family and
the int8 quantised models).
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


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
        steps.append(argv)
    return steps


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.reproduce", description=__doc__.splitlines()[0])
    p.add_argument("cards", nargs="+", type=Path, help="model cards (JSON), run in this order")
    p.add_argument("--dry-run", action="store_true", help="print the commands only")
    a = p.parse_args(argv)
    for card in a.cards:
        for step in commands(card):
            print(f"[{card.name}] {' '.join(step)}", file=sys.stderr, flush=True)
            if not a.dry_run:
                subprocess.run(step, cwd=REPO, check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
