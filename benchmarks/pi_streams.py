"""BER of the Pi camera's three streams at the same scenes (docs/pi.md, "Clean pixels").

    python benchmarks/pi_streams.py [--frames 60] [--out build/pi-streams]

For each scene (exposure x SNR, the paper's link otherwise, 64 columns of a 1920x1080
sensor, source over 94 % of the rows), occ-sim writes three captures of the same scene:

* ``raw``:     the sensor's SRGGB10_CSI2P frames (linear, 10-bit, black level 64), green sites;
* ``clean``:   the processed stream as the receiver sets the ISP: sRGB tone curve, no
               sharpening / denoise / adaptive contrast, 8-bit;
* ``default``: the processed stream with the ISP at its defaults (a model: denoise, adaptive
               contrast, the Pi's default tone curve, sharpening), decoded as sRGB;
* ``denoise`` / ``sharpen`` / ``curve``: the clean settings with one default left on
               (``--modes`` picks; the first three by default).

Each is decoded by ``occ-rx --replay`` (the default equalizer) and scored against the
simulator's truth (SPEC section 1's BER: a missed packet counts half its bits).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from receiver.io.capture import read_truth
from receiver.phy.link import LinkParams
from receiver.tools.scoring import score_packets
from receiver.tools.simulate import SimConfig, write_capture, write_isp_capture, write_raw_capture

EXPOSURES = (161.0, 444.0, 633.0)
SNRS = (10.0, 15.0, 20.0)
MODES = ("raw", "clean", "default", "denoise", "sharpen", "curve")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--out", default="build/pi-streams")
    p.add_argument("--json", default=None, help="write the results here too")
    p.add_argument("--exposures", type=float, nargs="+", default=list(EXPOSURES))
    p.add_argument("--snrs", type=float, nargs="+", default=list(SNRS))
    p.add_argument("--seed-offset", type=int, default=0, help="other scenes of the same kind")
    p.add_argument("--modes", nargs="+", default=list(MODES[:3]), choices=MODES)
    a = p.parse_args(argv)
    rows = []
    t0 = time.monotonic()
    for exp in a.exposures:
        for snr in a.snrs:
            cfg = SimConfig(link=LinkParams(exposure_us=exp), snr_db=snr, source_rows=(0.03, 0.97),
                            seed=int(exp * 10 + snr) + a.seed_offset).keep_columns(64)
            for mode in a.modes:
                out = Path(a.out) / f"{mode}_{exp:g}us_{snr:g}dB"
                if mode == "raw":
                    write_raw_capture(cfg, a.frames, out)
                elif mode == "clean":
                    write_capture(cfg, a.frames, out)
                else:
                    write_isp_capture(cfg, a.frames, out, mode)
                run = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(out)],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                if run.returncode != 0:  # a failed decode must not read as missed packets
                    raise SystemExit(f"occ-rx --replay {out} failed ({run.returncode}): {run.stderr[-500:]}")
                decoded = [json.loads(x) for x in run.stdout.splitlines() if x.strip()]
                s = score_packets((read_truth(out) or {})["packets"], decoded)
                rows.append({"mode": mode, "exposure_us": exp, "snr_db": snr, "bits": s.bits,
                             "errors": s.errors, "ber": s.ber, "missed": s.missed, "packets": s.packets,
                             "false": s.false_packets})
                print(f"{mode:8s} {exp:5g} us {snr:4g} dB: {s.describe()}, {s.missed} of {s.packets} missed, "
                      f"{s.false_packets} false", flush=True)
    print(f"{time.monotonic() - t0:.0f} s", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
