"""The ``occ-train`` entry point: a clear message where the trainer's packages are missing.

A Raspberry Pi installs the receiver only (no torch; scripts/install-pi.sh), yet a wheel's
entry points are installed with it.  This checks first and says what is missing.
"""

from __future__ import annotations

import importlib.util
import sys

NEEDS = {"occ-train": ("torch", "onnx")}


def _missing(prog: str) -> int | None:
    absent = [m for m in NEEDS[prog] if importlib.util.find_spec(m) is None]
    if not absent:
        return None
    print(f"{prog}: needs {', '.join(absent)}, which this installation does not have (a receiver-only "
          f"install, e.g. a Raspberry Pi). Train and evaluate on a PC: pip install torch==2.13.0 && "
          f"pip install '.[train]' (docs/training.md); the receiver itself is occ-rx.", file=sys.stderr)
    return 2


def train(argv: list[str] | None = None) -> int:
    code = _missing("occ-train")
    if code is not None:
        return code
    from trainer.train import main

    return main(argv)
