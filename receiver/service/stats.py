"""Live counters of the daemon: frames in and out, packets, drops, time per stage.

One :class:`Stats` is shared by the capture thread, the decode thread and the sinks;
every update takes a lock, so counts are exact.  :meth:`Stats.window` gives rates over
the last reporting period for the periodic log line and systemd's ``STATUS=``.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field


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
    "frames_in",  # frames the camera delivered
    "frames_decoded",  # frames the decoder finished
    "frames_dropped",  # frames the decoder could not keep up with (frame queue full)
    "frames_bad",  # corrupt/unreadable frames reported and skipped
    "frames_unprocessed",  # frames still queued when a stop was requested
    "frames_recorded",
    "packets",  # packets published
    "candidates",
    "rejected",  # header candidates that failed the checks
    "camera_restarts",
    "decoder_errors",
)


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

    def snapshot(self) -> dict:
        with self._lock:
            return {
                "counts": dict(self.counts),
                "stages": {k: (v.count, v.mean_ms, v.max_ms) for k, v in self.stages.items()},
                "elapsed_s": time.monotonic() - self.started,
            }

    def window(self) -> dict:
        """Rates since the previous call (fps in/out, packets per second)."""
        with self._lock:
            now = time.monotonic()
            dt = max(now - self._window_start, 1e-9)
            d = {k: self.counts[k] - self._window_counts.get(k, 0) for k in self.counts}
            self._window_start, self._window_counts = now, dict(self.counts)
        return {"dt_s": dt, "fps_in": d["frames_in"] / dt, "fps_out": d["frames_decoded"] / dt,
                "packets_per_s": d["packets"] / dt, "delta": d}


def format_status(stats: Stats, sink_info: str = "", window: dict | None = None) -> str:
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
    if c["camera_restarts"]:
        parts.append(f"camera restarts {c['camera_restarts']}")
    if sink_info:
        parts.append(sink_info)
    return ", ".join(parts)


def format_stages(stats: Stats) -> str:
    st = stats.snapshot()["stages"]
    return ", ".join(f"{k} {mean:.1f} ms (max {mx:.1f})" for k, (n, mean, mx) in sorted(st.items()))


def stats_line(stats: Stats, sinks: dict | None = None, time: str | None = None):
    """The counters as a stats line (``"class": "stats"``, SPEC section 3) for the sinks: every
    counter since the start, the uptime, and each sink's own counters (``sinks``)."""
    from receiver.types import Line

    snap = stats.snapshot()
    fields = {"uptime_s": round(snap["elapsed_s"], 3), **snap["counts"]}
    if sinks:
        fields["sinks"] = sinks
    return Line("stats", fields, time=time)
