"""Merge validation-grid cell files (``occ-rx validate``'s ``cells.jsonl``) into one.

    python scripts/merge_grid_cells.py OLD.jsonl [NEWER.jsonl ...] OUT.jsonl

A later file's cell replaces an earlier file's cell of the same (camera, exposure, SNR, method).
``auto``'s cells are dropped: they check a table, so they are measured again once the merged
cells have made the new one (``occ-rx validate --out DIR --report-only --install``, then
``--methods auto``).  docs/auto.md, "Session 7", used it for the 8,000-bit cells.
"""
from __future__ import annotations

import json
import sys


def merge(paths: list[str], out_path: str) -> int:
    cells: dict[tuple, dict] = {}
    for path in paths:
        with open(path) as f:
            for line in f:
                c = json.loads(line)
                cells[(c["camera"], c["exposure_us"], c["snr_db"], c["method"])] = c
    kept = [c for c in cells.values() if c["method"] != "auto"]
    with open(out_path, "w") as f:
        for c in kept:
            f.write(json.dumps(c) + "\n")
    print(f"{len(kept)} cells written to {out_path}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    sys.exit(merge(sys.argv[1:-1], sys.argv[-1]))
