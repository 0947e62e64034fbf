"""The SNR at the FEC limit on a wide source: the ROI's own 16 columns against the column binning.

The validation table's cells (``occ-rx validate``, docs/grid) are ROIs of 16 of the source's columns,
measured with the column binning off (``receiver.tools.grid.TABLE_PREPROCESSING``), so its FEC crossings
say what a 16-column source gives.  A real source is usually wider, and where the noise costs each ROI
column averages up to 8 of its columns (receiver/frontend/binning.py).  This measures both on the same
occ-sim frames, made and decoded as the table's cells are (``receiver.tools.grid``'s ``FrameStore`` and
``measure``) but for the source's width: ``--columns`` wide (160: occ-sim's own), IMX219 1080p timing,
18-bit packets, at the issue's reference ESRs, each SNR (docs/spec.md's camera-domain SNR, per pixel) on
fresh frames until ``--min-bits`` data bits, in 1 dB steps from ``--snr-from`` until two SNRs in a row
pass; the crossing is log-interpolated as the grid's (receiver.tools.grid_report.fec_crossing).

    python benchmarks/binning_fec.py --json build/binning_fec.json      # about a minute on one core (this VM)
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from receiver.frontend.preprocess import PreprocessConfig  # noqa: E402
from receiver.phy.sensors import SENSORS  # noqa: E402
from receiver.tools.grid import TABLE_PREPROCESSING, FrameStore, Point, measure  # noqa: E402
from receiver.tools.grid_report import FEC_LIMIT, fec_crossing  # noqa: E402
from receiver.tools.simulate import SimError  # noqa: E402

CHIP_US = 94.5


def seeds(esr: float):
    """This benchmark's own seeds for a point at ``esr`` (not the table's: its frames are not the table's cells)."""
    return lambda point, snr_db: int(1000 * esr + 10 * snr_db)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--esr", type=float, nargs="+", default=[1.7, 3.3, 4.7, 6.7])
    ap.add_argument("--camera", default="imx219-1080p")
    ap.add_argument("--columns", type=int, default=160, help="the source's width in columns")
    ap.add_argument("--methods", nargs="+", default=["auto", "mlse"])
    ap.add_argument("--snr-from", type=float, default=-10.0)
    ap.add_argument("--snr-to", type=float, default=16.0)
    ap.add_argument("--min-bits", type=int, default=1600)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    ts = SENSORS[a.camera].row_period_us
    rows, t0 = [], time.time()
    for esr in a.esr:
        exposure = round(esr * CHIP_US, 1)  # ESR: the exposure over the chip time (docs/spec.md)
        store = FrameStore(Point(exposure, ts, a.camera), a.min_bits, columns=a.columns, seed=seeds(esr))
        for method in a.methods:
            for binned in (False, True):
                pre = PreprocessConfig() if binned else TABLE_PREPROCESSING
                cells, ok_run, snr = [], 0, a.snr_from
                while snr <= a.snr_to and ok_run < 2:
                    try:
                        c = measure(store, snr, method, preprocess_config=pre)
                    except SimError:  # occ-sim cannot show this much noise (clipping at black and full scale)
                        snr += 1.0
                        continue
                    cells.append(c)
                    ok_run = ok_run + 1 if c["ber"] is not None and c["ber"] <= FEC_LIMIT else 0
                    print(f"ESR {esr} {method} {'binned' if binned else '16 columns'} {snr:+.0f} dB: BER "
                          f"{c['ber'] if c['ber'] is not None else float('nan'):.2e} ({c['bits']} bits, x{c['binned']}) "
                          f"[{time.time() - t0:.0f} s]", file=sys.stderr, flush=True)
                    snr += 1.0
                low = bool(cells) and cells[0]["ber"] is not None and cells[0]["ber"] <= FEC_LIMIT
                rows.append({"esr": esr, "exposure_us": exposure, "method": method, "binned": binned,
                             "fec_snr_db": fec_crossing(cells), "at_or_below": low, "cells": cells})
    print("| ESR | exposure | method | SNR at FEC, 16 columns | SNR at FEC, binned |")
    print("|---|---|---|---|---|")
    for esr in a.esr:
        for method in a.methods:
            r = {x["binned"]: x for x in rows if x["esr"] == esr and x["method"] == method}
            def fmt(x):  # the lowest SNR occ-sim reaches already passing: at or below it
                v = x["fec_snr_db"]
                return "-" if v is None else f"{'<= ' if x['at_or_below'] else ''}{v:.1f} dB"
            print(f"| {esr} | {r[False]['exposure_us']:g} us | {method} | {fmt(r[False])} | {fmt(r[True])} |")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"camera": a.camera, "columns": a.columns, "min_bits": a.min_bits,
                                      "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
