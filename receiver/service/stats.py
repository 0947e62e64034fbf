"""Live counters of the daemon: frames in and out, packets, drops, time per stage.

One :class:`Stats` is shared by the capture thread, the decode thread and the sinks;
every update takes a lock, so counts are exact.  :meth:`Stats.window` gives rates over
the last reporting period for the periodic log line and systemd's ``STATUS=``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class StageTime:
    count: int = 0
    total_ms: float = 0.0
    max_ms: float = 0.0

    def add(self, ms: float) -> None:
        self.count += 1
        self.total_ms += ms
        self.max_ms = max(self.max_ms, ms)

    @property
    def mean_ms(self) -> float:
        return self.total_ms / self.count if self.count else 0.0


COUNTERS = (
    # every frame read is counted once in frames_in and ends in exactly one of the next four:
    # frames_in == frames_decoded + decoder_errors + frames_dropped + frames_unprocessed
    "frames_in",  # frames the camera delivered
    "frames_decoded",  # frames the decoder finished
    "decoder_errors",  # frames the decoder failed on (reported and skipped)
    "frames_dropped",  # frames the decoder could not keep up with (frame queue full)
    "frames_unprocessed",  # frames read but not decoded because a stop or reload came first
    "frames_bad",  # corrupt/unreadable frames the source reported and skipped (never in frames_in)
    "frames_idle",  # decoded frames whose source showed no modulation (not sending): no packet looked for
    "frames_recorded",
    "record_errors",  # frames (or capture.json) the recorder failed to write
    "packets",  # packets published
    "candidates",
    "rejected",  # header candidates that failed the checks
    "camera_restarts",  # camera faults and failed (re)starts
    "warnings",  # warnings of the decoder and the source, logged or rolled up
)


class FrameTimes:
    """Decode time per frame in bounded memory: exact count and mean over the whole run, median and
    95th percentile over the last ``window`` frames (a ring buffer)."""

    def __init__(self, window: int = 4096) -> None:
        self._ring = np.zeros(int(window), dtype=np.float64)
        self.count = 0
        self.total_ms = 0.0

    def add(self, ms: float) -> None:
        self._ring[self.count % self._ring.size] = ms
        self.count += 1
        self.total_ms += ms

    def recent(self) -> np.ndarray:
        return self._ring[: min(self.count, self._ring.size)]

    def describe(self) -> str:
        if not self.count:
            return "no frame decoded"
        r = self.recent()
        return (f"{self.total_ms / self.count:.1f} ms mean, {np.median(r):.1f} ms median, "
                f"{np.percentile(r, 95):.1f} ms 95th percentile")


@dataclass
class Stats:
    started: float = field(default_factory=time.monotonic)
    stages: dict[str, StageTime] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._lock = threading.Lock()
        self.counts = dict.fromkeys(COUNTERS, 0)
        self._window_start = time.monotonic()
        self._window_counts = dict(self.counts)

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counts[name] = self.counts.get(name, 0) + n

    def time(self, stage: str, ms: float) -> None:
        with self._lock:
            self.stages.setdefault(stage, StageTime()).add(float(ms))

    def __getitem__(self, name: str) -> int:
        with self._lock:
            return self.counts.get(name, 0)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {
                "counts": dict(self.counts),
                "stages": {k: (v.count, v.mean_ms, v.max_ms) for k, v in self.stages.items()},
                "elapsed_s": time.monotonic() - self.started,
            }

    def window(self) -> dict[str, Any]:
        """Rates since the previous call (fps in/out, packets per second)."""
        with self._lock:
            now = time.monotonic()
            dt = max(now - self._window_start, 1e-9)
            d = {k: self.counts[k] - self._window_counts.get(k, 0) for k in self.counts}
            self._window_start, self._window_counts = now, dict(self.counts)
        return {"dt_s": dt, "fps_in": d["frames_in"] / dt, "fps_out": d["frames_decoded"] / dt,
                "packets_per_s": d["packets"] / dt, "delta": d}


def format_status(stats: Stats, sink_info: str = "", window: dict[str, Any] | None = None) -> str:
    """One line of live counters (the periodic log line and systemd's STATUS=)."""
    c = stats.snapshot()["counts"]
    parts = []
    if window is not None:
        parts.append(f"{window['fps_in']:.1f} fps in, {window['fps_out']:.1f} fps out")
    parts.append(f"frames {c['frames_decoded']}/{c['frames_in']}")
    parts.append(f"packets {c['packets']}")
    parts.append(f"dropped frames {c['frames_dropped']}")
    if c["frames_bad"]:
        parts.append(f"bad frames {c['frames_bad']}")
    if c["decoder_errors"]:
        parts.append(f"decoder errors {c['decoder_errors']}")
    if c["record_errors"]:
        parts.append(f"record errors {c['record_errors']}")
    if c["camera_restarts"]:
        parts.append(f"camera restarts {c['camera_restarts']}")
    if sink_info:
        parts.append(sink_info)
    return ", ".join(parts)


def format_stages(stats: Stats) -> str:
    st = stats.snapshot()["stages"]
    return ", ".join(f"{k} {mean:.1f} ms (max {mx:.1f})" for k, (n, mean, mx) in sorted(st.items()))


def stats_line(stats: Stats, sinks: dict | None = None, time: str | None = None):
    """The counters as a stats line (``"class": "stats"``, docs/spec.md section 3) for the sinks: every
    counter since the start, the uptime, and each sink's own counters (``sinks``)."""
    from receiver.types import Line

    snap = stats.snapshot()
    fields = {"uptime_s": round(snap["elapsed_s"], 3), **snap["counts"]}
    if sinks:
        fields["sinks"] = sinks
    return Line("stats", fields, time=time)
