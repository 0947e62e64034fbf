"""What the exposure self-calibration costs per frame (issue 12, item 4), against no calibration in
the same run: whole 1920x1080 occ-sim frames, every decoder fed the same frame in turn.  The default
equalizer is the default path's, ``auto`` (``mlse`` at this scene, declared or true): its output
depends on the exposure, so the cost includes the frames a calibrated exposure is on trial
(``receiver.pipeline.CalibrationGate``: decoded with both exposures).  ``--equalizer none`` isolates
the measurement itself (the threshold reads no exposure, so no measured one ever pays).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/calibration_cost.py [--frames 90] [--equalizer auto]

Prints the mean ms per frame (wall, and this thread's CPU time, the steadier figure on a shared machine) of each schedule, the amortised cost (mean minus the baseline's), the
first frame's cost (the exposure scan) and the estimate each schedule ended with; docs/auto.md quotes it.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time

import numpy as np

from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, Simulator


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--frames", type=int, default=90)
    p.add_argument("--schedules", type=int, nargs="+", default=[0, 1, 10, 30])
    p.add_argument("--equalizer", default="auto", help="the equalizer of every decoder (default: auto)")
    a = p.parse_args()
    logging.getLogger("occ-rx").setLevel(logging.ERROR)
    cfg = SimConfig(link=LinkParams(exposure_us=444.0), declared_exposure_us=355.2, snr_db=20.0,
                    source_rows=(0.05, 0.95), seed=21)
    sim = Simulator(cfg)
    decs = {n: FrameDecoder(cfg.scene(), equalizer=a.equalizer, calibrate_every=n) for n in a.schedules}
    times: dict[int, list[float]] = {n: [] for n in a.schedules}
    cpu: dict[int, list[float]] = {n: [] for n in a.schedules}
    last = {}
    cpu0 = time.process_time()
    for k in range(a.frames):
        frame = sim.render(k)
        for n, dec in decs.items():  # rows take turns on the same frame: the same load for every figure
            t, c = time.perf_counter(), time.thread_time()
            res = dec.decode(frame)
            times[n].append(time.perf_counter() - t)
            cpu[n].append(time.thread_time() - c)
            last[n] = res.exposure_us
    base = float(np.mean(times[a.schedules[0]])) * 1e3
    base_cpu = float(np.mean(cpu[a.schedules[0]])) * 1e3
    print(f"whole frames 1920x1080, true exposure 444 us declared 355.2 us (-20 %), 20 dB, {a.frames} frames, "
          f"equalizer {a.equalizer}; "
          f"{platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, "
          f"CPU {time.process_time() - cpu0:.0f} s")
    for n in a.schedules:
        t = np.array(times[n]) * 1e3
        c = np.array(cpu[n]) * 1e3
        label = "off" if n == 0 else f"every {n} (first {FrameDecoder.CAL_WARMUP} frames, then every {n}-th)"
        print(f"calibrate {label:45s}: mean {t.mean():7.2f} ms/frame, median {np.median(t):6.2f}, "
              f"first frame {t[0]:7.1f} ms, amortised cost {t.mean() - base:+7.2f} ms/frame wall, "
              f"{c.mean() - base_cpu:+7.2f} ms/frame CPU (first frame {c[0]:.0f} ms CPU); "
              f"decoded with {last[n]:.1f} us")


if __name__ == "__main__":
    main()
