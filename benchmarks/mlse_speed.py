"""The MLSE detector against an earlier revision of itself: same ROIs, in turns, same decisions.

The module ``receiver/equalizers/mlse.py`` of ``--against`` (a git revision, default dff610a, the
last one before the batched timing search) is loaded beside today's.  Both detect the same occ-sim
ROIs (the validation grid's scenes, 1080 x 48, at ``--snr``) in turns, three rounds; the table
gives each one's median ``detect`` time, their ratio, and whether the two gave the same bits.

    python benchmarks/mlse_speed.py [--against dff610a] [--snr 15] [--frames 12]

Receiver only (numpy, opencv, onnxruntime); run it from a git checkout.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from receiver.equalizers.mlse import MlseEqualizer
from receiver.frontend.preprocess import Preprocessor
from receiver.tools import grid
from receiver.tools.bench import platform_line

POINTS = [("imx219-1080p", e) for e in (160.0, 310.0, 444.0, 635.0, 785.0)] + \
         [("imx708-2304x1296", e) for e in (160.0, 310.0, 444.0, 635.0, 785.0)]


def load_revision(rev: str):
    """The mlse module of git revision ``rev``, imported under another name."""
    src = subprocess.run(["git", "show", f"{rev}:receiver/equalizers/mlse.py"], check=True,
                         capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / "mlse_then.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("mlse_then", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--against", default="dff610a", help="git revision to compare with (default %(default)s)")
    ap.add_argument("--snr", type=float, default=15.0, help="camera-domain SNR of the scenes (default %(default)s)")
    ap.add_argument("--frames", type=int, default=12, help="frames per point (default %(default)s)")
    a = ap.parse_args(argv)
    then = load_revision(a.against)
    periods = grid.row_periods()
    print(platform_line())
    print(f"mlse detect, {a.against} against this tree; {a.frames} frames a point at {a.snr:g} dB, 3 rounds in turns")
    print("| ESR | rows per chip | before, ms | now, ms | x faster | same bits |")
    print("|---|---|---|---|---|---|")
    for camera, exposure in POINTS:
        frames, cfg = grid.FrameStore(grid.Point(exposure, periods[camera], camera), 200).get(a.snr)
        pre = Preprocessor(cfg.scene())
        rois = [r for r in (pre.process(f, cfg.scene().link).roi for f, _ in frames[: a.frames]) if r is not None]
        old, new = then.MlseEqualizer(), MlseEqualizer()
        same = all(np.array_equal(old.detect(r).bits, new.detect(r).bits) for r in rois)  # also warms both
        times: dict[str, list[float]] = {"old": [], "new": []}
        for _ in range(3):
            for name, eq in (("old", old), ("new", new)):
                for r in rois:
                    t = time.perf_counter()
                    eq.detect(r)
                    times[name].append(time.perf_counter() - t)
        to, tn = statistics.median(times["old"]), statistics.median(times["new"])
        print(f"| {cfg.link.esr:.2f} | {cfg.link.rows_per_chip:.2f} | {1e3 * to:.2f} | {1e3 * tn:.2f} | "
              f"{to / tn:.2f} | {'yes' if same else 'NO'} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
