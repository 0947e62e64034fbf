"""Stamina soak (issue 16): many frames through the real daemon, memory and log volume measured.

    nice -n 10 .venv/bin/python benchmarks/soak.py [--frames 100000] [--scene dark|data|both]
    make soak                                      (both scenes, 100,000 frames each)

A small simulated capture (occ-sim: 64 x 1080 sRGB, 20 frames; ``dark``: the LED off, so
every frame warns "no lit source"; ``data``: the paper's link at 444 us and 20 dB) is looped by
:class:`LoopedReplay` (a real ReplayCamera whose frames carry ever-increasing indices and
timestamps) through :class:`receiver.service.daemon.Daemon` with the real decoder
(``--equalizer cae1d-lite-int8 --calibrate-every 0``, the defaults when the figures were taken),
the real stdout sink writing to /dev/null and the real log formatter writing to a counting
stream.  Replay runs at full speed.

Measured: RSS (``/proc/self/statm``) sampled every 2,000 frames; its spread after the warm-up
(the first ``--warmup`` frames) must stay within 5 MB; the log lines of each kind of warning
per statistics interval (``--stats-interval``) must be at most one (plus one roll-up line and
one statistics line per interval).  Prints one JSON object per scene; exits 1 if a bound fails.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from receiver.io.cameras.base import EndOfStream
from receiver.io.cameras.replay import ReplayCamera
from receiver.io.sinks import StdoutSink
from receiver.phy.framing import Framing
from receiver.service import cli
from receiver.service.config import resolve
from receiver.service.daemon import Daemon
from receiver.service.ratelimit import warning_kind
from receiver.tools.simulate import SimConfig, write_capture
from receiver.types import Frame

PAGE = os.sysconf("SC_PAGE_SIZE")


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * PAGE / 2**20


class LoopedReplay(ReplayCamera):
    """A capture replayed ``total`` frames long, over and over (indices and timestamps go on)."""

    def __init__(self, directory: str, total: int, on_frame=None) -> None:
        super().__init__(directory)
        self.total = int(total)
        self.served = 0
        self.on_frame = on_frame

    def read(self, timeout: float = 2.0) -> Frame:
        if self.served >= self.total:
            raise EndOfStream()
        try:
            frame = super().read(timeout)
        except EndOfStream:
            self.skip_to(0)  # the next loop
            frame = super().read(timeout)
        loop, n = divmod(self.served, len(self))
        self.served += 1
        period_ns = int(1e9 / self.scene.fps)
        frame = replace(frame, index=self.served - 1, timestamp_ns=(loop * len(self) + n) * period_ns)
        if self.on_frame is not None:
            self.on_frame(self.served)
        return frame


class CountingStream(io.TextIOBase):
    """Where the log goes: the kind of every line, in order (the text itself is not kept)."""

    def __init__(self) -> None:
        self.kinds: list[str] = []

    def write(self, s: str) -> int:
        for line in s.splitlines():
            if not line.strip():
                continue
            msg = line.split(": ", 1)[-1]  # after "HH:MM:SS LEVEL occ-rx:"
            if msg.startswith("frame "):
                msg = msg.split(": ", 1)[-1]
            self.kinds.append("roll-up" if msg.startswith("repeated warnings") else
                              "stats" if msg.startswith("stats:") else warning_kind(msg))
        return len(s)

    def per_interval_max(self) -> tuple[int, dict[str, int]]:
        """Statistics intervals seen, and the most lines of each kind in one of them (a statistics
        line closes an interval; the roll-up just before it belongs to the interval it closes)."""
        worst: dict[str, int] = {}
        now: dict[str, int] = {}
        intervals = 1
        for k in self.kinds:
            now[k] = now.get(k, 0) + 1
            if k == "stats":
                for kk, n in now.items():
                    worst[kk] = max(worst.get(kk, 0), n)
                now = {}
                intervals += 1
        for kk, n in now.items():
            worst[kk] = max(worst.get(kk, 0), n)
        return intervals, worst


def make_scene(kind: str, directory: Path) -> Path:
    cfg = SimConfig(snr_db=20.0, seed=11, framing=Framing(data_bits=42),
                    transmit="off" if kind == "dark" else "data").keep_columns(64)
    return write_capture(cfg, 20, directory)


def soak(kind: str, frames: int, warmup: int, stats_interval: float, workdir: Path) -> dict:
    cap = make_scene(kind, workdir / kind)
    samples: list[tuple[int, float]] = []

    def sample(n: int) -> None:
        if n % 2000 == 0:
            samples.append((n, rss_mb()))

    log_stream = CountingStream()
    cli.setup_logging("info", journal=False, stream=log_stream)
    # the configuration of the figures in docs/daemon.md (then the defaults): cae1d-lite-int8, no self-calibration
    s = resolve({"replay": str(cap), "stats_interval": stats_interval, "stdout": True,
                 "equalizer": "cae1d-lite-int8", "calibrate_every": 0})
    with open(os.devnull, "w") as devnull:
        d = Daemon(s, camera_factory=lambda st: LoopedReplay(st.replay, frames, on_frame=sample),
                   sinks=[StdoutSink(devnull)])
        t0 = time.monotonic()
        code = d.run()
        wall = time.monotonic() - t0
    c = d.stats.snapshot()["counts"]
    after = [mb for n, mb in samples if n > warmup]
    intervals, worst = log_stream.per_interval_max()
    return {
        "scene": kind, "frames": frames, "exit": code, "wall_s": round(wall, 1),
        "frames_decoded": c["frames_decoded"], "packets": c["packets"], "warnings": c["warnings"],
        "rss_mb_first": round(samples[0][1], 1) if samples else None,
        "rss_mb_after_warmup_min": round(min(after), 1) if after else None,
        "rss_mb_after_warmup_max": round(max(after), 1) if after else None,
        "rss_spread_mb": round(max(after) - min(after), 2) if after else None,
        "log_lines": len(log_stream.kinds), "stats_intervals": intervals,
        "log_lines_per_kind_per_interval_max": worst,
        "warning_kinds_tracked_at_end": d.warnings.kinds(),
    }


def check(r: dict) -> list[str]:
    bad = []
    if r["exit"] != 0 or r["frames_decoded"] != r["frames"]:
        bad.append(f"{r['scene']}: exit {r['exit']}, {r['frames_decoded']} of {r['frames']} frames decoded")
    if r["rss_spread_mb"] is not None and r["rss_spread_mb"] > 5.0:
        bad.append(f"{r['scene']}: RSS spread {r['rss_spread_mb']} MB after warm-up (at most 5)")
    for k, n in r["log_lines_per_kind_per_interval_max"].items():
        if n > 1:
            bad.append(f"{r['scene']}: {n} log lines of kind {k!r} in one statistics interval")
    return bad


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=100_000)
    p.add_argument("--warmup", type=int, default=10_000)
    p.add_argument("--stats-interval", type=float, default=30.0)
    p.add_argument("--scene", choices=("dark", "data", "both"), default="both")
    a = p.parse_args(argv)
    bad = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in (("dark", "data") if a.scene == "both" else (a.scene,)):
            r = soak(kind, a.frames, min(a.warmup, a.frames // 2), a.stats_interval, Path(tmp))
            r["machine"] = f"{platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}"
            print(json.dumps(r), flush=True)
            bad += check(r)
    for line in bad:
        print(f"soak: {line}", file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
