"""``auto`` on demosaiced frames: the validation grid's scenes with their noise spread over neighbouring columns.

occ-sim's pixels have independent noise; a processed camera stream's do not (demosaicing, the
ISP's denoise, JPEG).  This decodes the grid's occ-sim scenes (1080 x 48, 18-bit packets, >= 1,600
data bits a cell) after blurring every frame across its columns with ``--kernel`` (default
[1, 2, 1] / 4, a bilinear demosaic's spread), and reports per point what ``auto`` read as the SNR,
what it chose, and the BER, against the same frames unblurred.  The bar is the grid's: BER <= 1e-3
and no wrong packet.

    python benchmarks/demosaic_auto.py [--snr 20] [--cameras imx219-1080p] [--kernel 1 2 1]
    python benchmarks/demosaic_auto.py --equalizer cae --min-bits 8000 --exposures 635 --snr 11

Receiver only (numpy, opencv, onnxruntime).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace

import cv2
import numpy as np

from receiver.pipeline import FrameDecoder
from receiver.tools import grid
from receiver.tools.bench import platform_line
from receiver.tools.scoring import score_packets


def decode(frames, cfg, blur: np.ndarray | None, equalizer: str = "auto") -> dict:
    dec = FrameDecoder(cfg.scene(), equalizer=equalizer)
    truth, got, chosen, snr = [], [], set(), None
    for frame, tr in frames:
        if blur is not None:
            frame = replace(frame, image=cv2.filter2D(frame.image, -1, blur, borderType=cv2.BORDER_REFLECT))
        res = dec.decode(frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
        if res.equalizer:
            chosen.add(res.equalizer)
        snr = res.snr_db if res.snr_db is not None else snr
    s = score_packets(truth, got)
    snr = float("nan") if snr is None else snr
    return {"ber": s.ber, "errors": s.errors, "bits": s.bits, "wrong": s.false_packets, "snr": snr,
            "chosen": "+".join(sorted(chosen))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--snr", type=float, nargs="+", default=[20.0])
    ap.add_argument("--cameras", nargs="+", default=["imx219-1080p"])
    ap.add_argument("--exposures", type=float, nargs="+", default=list(np.arange(85.0, 786.0, 25.0)))
    ap.add_argument("--kernel", type=float, nargs="+", default=[1.0, 2.0, 1.0])
    ap.add_argument("--equalizer", default="auto", help="the equalizer to run (default %(default)s)")
    ap.add_argument("--min-bits", type=int, default=1600, help="data bits a cell at least (default %(default)s)")
    a = ap.parse_args(argv)
    k = np.asarray(a.kernel, np.float32)
    blur = (k / k.sum())[None, :]
    periods = grid.row_periods(a.cameras)
    print(platform_line())
    print(f"kernel {np.round(blur[0], 3).tolist()} across the columns of every frame")
    print(f"equalizer {a.equalizer}, at least {a.min_bits} data bits a cell")
    print("| camera | exposure | SNR | plain: read dB, chose, BER | blurred: read dB, chose, BER, wrong |")
    print("|---|---|---|---|---|")
    held = total = cae = 0
    for camera in a.cameras:
        for exposure in a.exposures:
            store = grid.FrameStore(grid.Point(float(exposure), periods[camera], camera), a.min_bits,
                                    max_frames=max(400, a.min_bits // 20))
            for snr in a.snr:
                frames, cfg = store.get(snr)
                p, b = decode(frames, cfg, None, a.equalizer), decode(frames, cfg, blur, a.equalizer)
                ok = b["ber"] <= 1e-3 and b["wrong"] == 0
                held += ok
                total += 1
                cae += "cae" in b["chosen"]
                print(f"| {camera} | {exposure:g} us | {snr:g} dB | {p['snr']:.1f}, {p['chosen']}, {p['ber']:.1e} "
                      f"({p['errors']:.0f} / {p['bits']}) | "
                      f"{b['snr']:.1f}, {b['chosen']}, {b['ber']:.1e} ({b['errors']:.0f} / {b['bits']}), {b['wrong']}"
                      f"{'' if ok else '  FAILS'} |", flush=True)
    print(f"blurred: {held} of {total} points hold; a CAE chosen at {cae}")
    return 0 if held == total else 1


if __name__ == "__main__":
    sys.exit(main())
