"""Issue 12's measurement of the scene-general CAE: BER over exposures and row periods, SNR at the FEC limit.

    .venv/bin/python benchmarks/general_cae.py grid  [--snr 20] [--bits 1700] [--json FILE]
    .venv/bin/python benchmarks/general_cae.py fec   [--exposures 161 312 633] [--json FILE]

``grid``: occ-sim scenes (lit rows 0.03..0.97, 64 columns kept, sRGB 8-bit, camera-domain SNR as
SPEC section 1 defines it) at every row period x exposure, each simulated until its truth holds
at least ``--bits`` data bits, decoded by ``FrameDecoder`` with each equalizer, scored by
``receiver.tools.scoring.score_packets`` (a missed packet counts half its bits).  None of these
scenes is a training window: the model was trained on ``trainer.general_data`` windows, never on
occ-sim frames, and at exposures and row periods drawn from continuous ranges.

``fec``: at each exposure (row period 18.904 us unless given), the BER over an SNR sweep, and
the SNR at which it reaches the FEC limit 3.8e-3 (linear interpolation of log10 BER between
the two sweep points around the crossing; 'not reached' if it never does, '<= lo' if the lowest
SNR already is below).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.scoring import Score, score_packets
from receiver.tools.simulate import SimConfig, simulate_frames

FEC_LIMIT = 3.8e-3
ROW_PERIODS_US = (13.36, 15.17, 18.904, 29.0)
EXPOSURES_US = (85.0, 150.0, 220.0, 312.0, 380.0, 444.0, 520.0, 633.0, 720.0, 800.0)


def scene(row_period_us: float, exposure_us: float, snr_db: float, seed: int,
          declared_us: float | None = None) -> SimConfig:
    return SimConfig(link=LinkParams(row_period_us=row_period_us, exposure_us=exposure_us), snr_db=snr_db,
                     source_rows=(0.03, 0.97), seed=seed, declared_exposure_us=declared_us).keep_columns(64)


def run_scene(cfg: SimConfig, equalizers: list[str], min_bits: int, models_dir=None,
              max_frames: int = 400) -> dict[str, dict]:
    """Each equalizer over the same frames, enough of them for ``min_bits`` data bits."""
    decs = {e: FrameDecoder(cfg.scene(), equalizer=e, models_dir=models_dir) for e in equalizers}
    truth: list[dict] = []
    got: dict[str, list] = {e: [] for e in equalizers}
    secs = {e: 0.0 for e in equalizers}
    frames, bits = 0, 0
    for frame, tr in simulate_frames(cfg, max_frames):
        truth += tr
        bits += sum(len(t["data_bits"]) for t in tr)
        frames += 1
        for e, d in decs.items():
            t0 = time.perf_counter()
            got[e] += [p.to_dict() for p in d.decode(frame).packets]
            secs[e] += time.perf_counter() - t0
        if bits >= min_bits:
            break
    out = {}
    for e in equalizers:
        s = score_packets(truth, got[e])
        out[e] = {"bits": s.bits, "errors": s.errors, "ber": s.ber, "missed": s.missed, "packets": s.packets,
                  "false_packets": s.false_packets, "describe": s.describe(), "frames": frames,
                  "ms_per_frame": round(1e3 * secs[e] / max(frames, 1), 2),
                  "warning": decs[e].model_warning}
    return out


def fec_crossing(points: list[tuple[float, float]]) -> str:
    """SNR (dB) where BER falls to the FEC limit, from (snr, ber) points sorted by SNR."""
    pts = sorted(points)
    if pts and pts[0][1] <= FEC_LIMIT:
        return f"<= {pts[0][0]:g}"
    for (s0, b0), (s1, b1) in zip(pts, pts[1:]):
        if b0 > FEC_LIMIT >= b1:
            l0, l1 = math.log10(max(b0, 1e-6)), math.log10(max(b1, 1e-6))
            f = (math.log10(FEC_LIMIT) - l0) / (l1 - l0) if l1 != l0 else 0.0
            return f"{s0 + f * (s1 - s0):.1f}"
    return "not reached"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("grid", "fec"))
    p.add_argument("--equalizers", nargs="+", default=["cae"])
    p.add_argument("--row-periods", type=float, nargs="+", default=None)
    p.add_argument("--exposures", type=float, nargs="+", default=None)
    p.add_argument("--snr", type=float, nargs="+", default=None)
    p.add_argument("--bits", type=int, default=1700)
    p.add_argument("--declared-factor", type=float, default=1.0, help="declared exposure = true x this")
    p.add_argument("--models-dir", default=None)
    p.add_argument("--seed", type=int, default=5)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    rows = []
    if a.mode == "grid":
        periods = a.row_periods or list(ROW_PERIODS_US)
        exposures = a.exposures or list(EXPOSURES_US)
        snrs = a.snr or [20.0]
    else:
        periods = a.row_periods or [18.904]
        exposures = a.exposures or [161.0, 312.0, 633.0]
        snrs = a.snr or [0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0]
    for ts in periods:
        for exp in exposures:
            for snr in snrs:
                declared = exp * a.declared_factor if a.declared_factor != 1.0 else None
                cfg = scene(ts, exp, snr, a.seed, declared)
                res = run_scene(cfg, a.equalizers, a.bits, a.models_dir)
                link = cfg.link
                row = {"row_period_us": ts, "exposure_us": exp, "declared_us": declared, "snr_db": snr,
                       "esr": round(link.esr, 3), "rows_per_chip": round(link.rows_per_chip, 3), "results": res}
                rows.append(row)
                print(f"Ts {ts:6.2f}  exp {exp:6.1f} (ESR {link.esr:5.2f}, {link.rows_per_chip:4.2f} rows/chip)  "
                      f"{snr:5.1f} dB  " + "  ".join(f"{e}: {r['describe']} [{r['missed']} missed, "
                                                     f"{r['false_packets']} false, {r['ms_per_frame']} ms]"
                                                     for e, r in res.items()), flush=True)
    if a.mode == "fec":
        for ts in periods:
            for exp in exposures:
                for e in a.equalizers:
                    pts = [(r["snr_db"], r["results"][e]["ber"]) for r in rows
                           if r["row_period_us"] == ts and r["exposure_us"] == exp]
                    print(f"FEC limit: Ts {ts} exp {exp} (ESR {exp / 94.5:.2f}) {e}: {fec_crossing(pts)} dB")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
