"""Does the general CAE fail at the Manchester nulls because of its windows' edges?  (issue 12)

Near ESR 4, 6 and 8 the row signal carries only differences of bits 2, 3 or 4 apart, so an
equalizer must see a long stretch of them; a 256-row window's edge rows see little.  This
measures ``--equalizer cae`` on the validation grid's scenes (occ-sim, 1080 x 48, 18-bit packets,
>= 1,600 data bits a cell) with the windows' unused outer margin at its default (12 rows) and wider
(more windows a frame, each row taken from nearer a window's centre).  If the edges were the cause,
the wider margin would bring the BER down.

    python benchmarks/null_margins.py [--margins 12 80] [--exposures 385 560 760] [--snr 20 30]

Receiver only; it changes ``receiver.equalizers.windows``'s margin for its own process only.
"""

from __future__ import annotations

import argparse
import sys

import receiver.equalizers.windows as win
from receiver.tools import grid
from receiver.tools.bench import platform_line


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--margins", type=int, nargs="+", default=[12, 80])
    ap.add_argument("--exposures", type=float, nargs="+", default=[385.0, 560.0, 760.0])
    ap.add_argument("--snr", type=float, nargs="+", default=[20.0, 30.0])
    ap.add_argument("--camera", default="imx219-1080p")
    a = ap.parse_args(argv)
    starts, weights = win.window_starts, win.window_weights
    period = grid.row_periods([a.camera])[a.camera]
    print(platform_line())
    print("| exposure | ESR | SNR | margin | windows (972-row ROI) | BER | errors / bits | missed | wrong |")
    print("|---|---|---|---|---|---|---|---|---|")
    for exposure in a.exposures:
        store = grid.FrameStore(grid.Point(exposure, period, a.camera), 1600)
        for snr in a.snr:
            for m in a.margins:
                win.window_starts = lambda n, length=256, margin=None, fade=16, count=None, m=m: starts(n, length, m, fade, count)
                win.window_weights = lambda s, n, length=256, margin=None, fade=16, m=m: weights(s, n, length, m, fade)
                c = grid.measure(store, snr, "cae")
                k = len(starts(int(0.9 * 1080), 256, m))
                print(f"| {exposure:g} us | {c['esr']:.2f} | {snr:g} dB | {m} | {k} | {c['ber']:.2e} | "
                      f"{c['errors']:.0f} / {c['bits']} | {c['missed']} | {c['false_packets']} |", flush=True)
    win.window_starts, win.window_weights = starts, weights
    return 0


if __name__ == "__main__":
    sys.exit(main())
