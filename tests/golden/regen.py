"""Regenerate the golden replay corpus's expected output on purpose (``make golden``).

    python -m tests.golden.regen                 # every case's expected.jsonl from its committed capture
    python -m tests.golden.regen eq_mlse ...     # only these cases
    python -m tests.golden.regen --captures      # also re-simulate the captures (frames, capture.json)

Run it when a change of the receiver's output is intended (a new default equalizer, a decoder
change), look at ``git diff tests/golden`` and commit the result with the change that caused it.
"""

from __future__ import annotations

import argparse
import shutil
import sys

from receiver.tools.simulate import write_capture

from .corpus import CASES, normalise, run_replay


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.golden.regen", description=__doc__.splitlines()[0])
    p.add_argument("cases", nargs="*", help="case names (default: all)")
    p.add_argument("--captures", action="store_true", help="re-simulate the captures too")
    a = p.parse_args(argv)
    known = {c.name: c for c in CASES}
    unknown = sorted(set(a.cases) - set(known))
    if unknown:
        p.error(f"unknown case(s) {unknown}; known: {sorted(known)}")
    failed = 0
    for case in (known[n] for n in a.cases) if a.cases else CASES:
        if a.captures:
            shutil.rmtree(case.path, ignore_errors=True)
            write_capture(case.config(), case.frames, case.path)
            (case.path / "truth.json").unlink(missing_ok=True)  # scoring is not the corpus's business
        proc = run_replay(case)
        if proc.returncode != 0:
            print(f"{case.name}: occ-rx exited {proc.returncode}: {proc.stderr.strip()[-400:]}", file=sys.stderr)
            failed += 1
            continue
        text = normalise(proc.stdout)
        (case.path / "expected.jsonl").write_text(text)
        n = text.count("\n")
        note = "" if (n > 0) == case.expect_packets else "  <- NOT WHAT THE CASE EXPECTS"
        print(f"{case.name}: {n} packet line(s){note}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
