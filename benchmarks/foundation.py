"""Speed of the paper's synthetic generator and of the capture simulator, each against a
baseline measured in the same run.

    .venv/bin/python benchmarks/foundation.py [--quick]

Prints wall and CPU seconds (CPU time is the steadier figure on a shared machine) and the
machine's load average, which the figures in docs/benchmarks.md quote beside them.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import numpy as np

from receiver.tools.simulate import SimConfig, Simulator, write_capture
from trainer.generator import GeneratorConfig, generate


def per_pair_generator(cfg: GeneratorConfig, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Baseline: the paper's recipe one pair at a time in the tick domain (np.repeat to 100 ns
    ticks, moving average by a running sum, sample every Ts, min-max, 0.5, AWGN)."""
    rng = np.random.default_rng(seed)
    ts, sym, exp = cfg.ticks
    span = cfg.rows * ts + exp + sym
    n_bits = -(-span // (2 * sym)) + 1
    x_out = np.empty((n, 1, cfg.rows, cfg.cols), np.float32)
    y_out = np.empty_like(x_out)
    for i in range(n):
        bits = rng.integers(0, 2, n_bits)
        wave = np.repeat(np.stack([1 - bits, bits], -1).ravel().astype(float), sym)
        c = np.concatenate([[0.0], np.cumsum(wave)])
        idx = rng.integers(0, sym) + ts * np.arange(cfg.rows)
        raw = (c[idx + exp] - c[idx]) / exp
        x = (raw - raw.min()) / (np.ptp(raw) or 1.0) * cfg.compression
        sigma = np.sqrt(np.mean(x**2) / 10 ** (rng.uniform(*cfg.snr_db) / 10))
        x_out[i, 0] = x[:, None] + sigma * rng.standard_normal((cfg.rows, cfg.cols))
        y_out[i, 0] = wave[idx][:, None]
    return x_out, y_out


def timed(fn, *args):
    t, c = time.perf_counter(), time.process_time()
    fn(*args)
    return time.perf_counter() - t, time.process_time() - c


def bench_generator(n: int, n_base: int, reps: int) -> None:
    cfg = GeneratorConfig(snr_db=(0.0, 20.0))
    generate(cfg, 100, 0)
    for r in range(reps):
        w, c = timed(generate, cfg, n, r)
        bw, bc = (v * n / n_base for v in timed(per_pair_generator, cfg, n_base, r))
        print(f"generator {n} pairs: {w:.2f} s wall / {c:.2f} s cpu; per-pair baseline "
              f"({n_base} pairs scaled) {bw:.1f} s wall / {bc:.1f} s cpu; speed-up {bc / c:.1f}x (cpu)")


def bench_simulator(frames_full: int, frames_crop: int) -> None:
    def direct(sim: Simulator, k: int) -> None:  # baseline: every pixel through noise + gamma
        rng = np.random.default_rng(k)
        lin = sim.linear_frame(k)
        planes = [sim._camera(lin * s, rng) for s in (sim.cfg.other_planes, 1.0, sim.cfg.other_planes)]
        np.stack(planes, axis=-1)

    for name, cfg, n in [("1920x1080 RGB 8-bit", SimConfig(), frames_full),
                         ("1920x1080 gray 8-bit", SimConfig(channel="gray"), frames_full),
                         ("1920x1080 RGB 16-bit", SimConfig(bit_depth=16), frames_full),
                         ("64x1080 RGB 8-bit (--keep-columns 64)", SimConfig().keep_columns(64), frames_crop),
                         ("64x1080 gray 8-bit", SimConfig(channel="gray").keep_columns(64), frames_crop)]:
        sim = Simulator(cfg)
        sim.render(0)
        w, c = timed(lambda: [sim.render(k) for k in range(n)])
        line = f"simulate_frames {name}: {n / w:.1f} frames/s wall ({n / c:.1f} cpu)"
        if cfg.channel != "gray" and cfg.out_width == 1920 and cfg.bit_depth == 8:
            bw, bc = timed(lambda: [direct(sim, k) for k in range(n)])
            line += f"; direct per-pixel baseline {n / bw:.1f} frames/s wall ({n / bc:.1f} cpu)"
        print(line)
    for name, cfg, n in [("1920x1080 RGB 8-bit PNG", SimConfig(), max(3, frames_full // 3)),
                         ("64x1080 RGB 8-bit PNG", SimConfig().keep_columns(64), frames_crop // 3)]:
        with tempfile.TemporaryDirectory() as d:
            w, c = timed(write_capture, cfg, n, d)
        print(f"write_capture {name}: {n / w:.1f} frames/s wall ({n / c:.1f} cpu)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer pairs and frames")
    a = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cpus, numpy {np.__version__}, "
          f"load average {os.getloadavg()[0]:.1f}")
    if a.quick:
        bench_generator(5000, 500, 1)
        bench_simulator(5, 50)
    else:
        bench_generator(35_500, 2000, 2)
        bench_simulator(20, 200)
    print(f"load average after: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
