"""A transmitted LED waveform: piecewise-constant levels between edge times, repeated cyclically.

Chips come from :meth:`receiver.phy.framing.Framing.packet_chips` (the one Manchester encoder);
a target turns them into edge times from its own clock.  A waveform may also be read from a file
of chip levels against time (CSV ``time_us,level``: each row starts a level that lasts until the
next row; the last row's time closes the cycle), which is what ``occ-tx --target csv`` writes and
what ``occ-sim --waveform`` reads.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from receiver.phy.framing import Framing


class WaveformError(ValueError):
    """A waveform that cannot describe a transmitter (or a file that holds none)."""


@dataclass(frozen=True)
class Waveform:
    """``levels[j]`` (0 = LED off .. 1 = on) holds on ``[edges_us[j], edges_us[j+1])``; the cycle
    ``[edges_us[0], edges_us[-1])`` repeats.  ``packets`` (optional) lists, for truth, the start of
    each packet's header within the cycle and its data bits."""

    edges_us: np.ndarray
    levels: np.ndarray
    packets: tuple[tuple[float, str], ...] = field(default_factory=tuple)
    packet_us: float | None = None  # nominal length of one packet (for truth)

    def __post_init__(self) -> None:
        e = np.asarray(self.edges_us, dtype=np.float64)
        lv = np.asarray(self.levels, dtype=np.float64)
        if e.ndim != 1 or lv.ndim != 1 or e.size != lv.size + 1 or lv.size == 0:
            raise WaveformError(f"a waveform needs n levels and n + 1 edges, got {lv.size} and {e.size}")
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(lv))):
            raise WaveformError("waveform edges and levels must be finite numbers")
        if np.any(np.diff(e) <= 0):
            raise WaveformError("waveform edge times must increase strictly")
        if lv.min() < 0 or lv.max() > 1:
            raise WaveformError("waveform levels must lie in [0, 1] (0 = LED off, 1 = on)")
        object.__setattr__(self, "edges_us", e)
        object.__setattr__(self, "levels", lv)

    @property
    def period_us(self) -> float:
        return float(self.edges_us[-1] - self.edges_us[0])

    @classmethod
    def from_chips(cls, chips: np.ndarray, chip_us: float, packets=(), packet_us=None) -> "Waveform":
        c = np.asarray(chips, dtype=np.float64)
        return cls(chip_us * np.arange(c.size + 1, dtype=np.float64), c, tuple(packets), packet_us)

    def merged(self) -> "Waveform":
        """The same waveform with runs of equal levels joined (fewer edges)."""
        keep = np.concatenate([[True], self.levels[1:] != self.levels[:-1]])
        idx = np.flatnonzero(keep)
        return Waveform(np.concatenate([self.edges_us[idx], self.edges_us[-1:]]), self.levels[idx],
                        self.packets, self.packet_us)

    # -- files ---------------------------------------------------------------
    def write_csv(self, path: str | Path) -> None:
        w = self.merged()
        with open(path, "w", newline="") as f:
            f.write(f"# occ-tx waveform: period {w.period_us:.6f} us; each row starts a level held until "
                    "the next row's time; the last row closes the cycle\n")
            out = csv.writer(f)
            out.writerow(["time_us", "level"])
            for t, v in zip(w.edges_us[:-1], w.levels):
                out.writerow([f"{t:.6f}", f"{v:g}"])
            out.writerow([f"{w.edges_us[-1]:.6f}", f"{w.levels[0]:g}"])

    @classmethod
    def read_csv(cls, path: str | Path) -> "Waveform":
        p = Path(path)
        try:
            text = p.read_text()
        except OSError as e:
            raise WaveformError(f"cannot read waveform file {p}: {e.strerror}") from None
        rows = [r for r in csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))]
        if rows and rows[0] and rows[0][0].strip() == "time_us":
            rows = rows[1:]
        if len(rows) < 2:
            raise WaveformError(f"{p}: a waveform file needs at least two rows of time_us,level")
        try:
            t = np.array([float(r[0]) for r in rows])
            v = np.array([float(r[1]) for r in rows])
        except (ValueError, IndexError):
            raise WaveformError(f"{p}: every row must be two numbers, time_us,level") from None
        try:
            return cls(t, v[:-1])
        except WaveformError as e:
            raise WaveformError(f"{p}: {e}") from None


def chips_for(packets: list[str], framing: Framing) -> tuple[np.ndarray, list[tuple[int, str]]]:
    """The chip stream of a packet list sent back to back, and each packet's first chip."""
    if not packets:
        raise WaveformError("no packets to send")
    chips = []
    starts = []
    pos = 0
    for bits in packets:
        if len(bits) != framing.data_bits or set(bits) - {"0", "1"}:
            raise WaveformError(f"packet {bits!r} must be {framing.data_bits} characters of 0 and 1")
        c = framing.packet_chips(np.frombuffer(bits.encode(), np.uint8) - ord("0"))
        starts.append((pos, bits))
        chips.append(c)
        pos += c.size
    return np.concatenate(chips), starts


def jittered_edges(edges: np.ndarray, jitter_us: float, rng: np.random.Generator) -> np.ndarray:
    """Edges moved by independent Gaussian jitter of ``jitter_us`` RMS, clipped to 0.45 of the
    shortest level so that edges stay in order; the cycle's two ends stay fixed."""
    if jitter_us <= 0:
        return edges
    lim = 0.45 * float(np.min(np.diff(edges)))
    e = edges + np.clip(rng.normal(0.0, jitter_us, edges.size), -lim, lim)
    e[0], e[-1] = edges[0], edges[-1]
    return e


def is_finite_positive(x: float) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0
