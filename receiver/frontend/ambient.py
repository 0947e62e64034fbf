"""A static ambient pattern over the source, measured over frames and taken out of each new frame.

Ambient light on a diffuser's face (or a textured surface the LED lights) adds a pattern to the
source's rows that the smooth fall-off fit (``falloff_profile``) cannot follow: features a few chips
across, as large as the data's swing at long exposures, where every equalizer then fails
(docs/other_camera.md, finding 7).  The pattern does not move between frames and the data does: the
transmitter's bits land on other rows in every frame.  So the rows' light averaged over the frames
*before* this one holds the pattern (and the fall-off), with the data averaged out to a residue of
about ``std / sqrt(n)``; less the fall-off fit, it is the pattern, and it is subtracted.

Subtracting it also adds that residue to every frame, so the correction acts only where the pattern
stands out of the average's own noise (:attr:`AmbientConfig.ratio`, a power ratio over the lit
rows), and then takes out the pattern's share ``1 - 1 / ratio`` of what it measured (the weight that
leaves the least error).  On a scene without a pattern the ratio stays near 1, the gate shut, and the
frames pass untouched.  A waveform locked to the frame rate (a square wave, a message repeated with a
period that divides the frame time) does not move between frames either; it is told from a pattern by
the rows' variance over frames, which data has and a pattern adds nothing to: a "pattern" of more than
4 times that variance's power is left in (:attr:`AmbientConfig.max_power_share`).

The pattern is kept per row of the frame (the mean of the ROI's columns, the level the preprocessor
measures anyway) in linear light, so that a fall-off fitted again or a ROI that moves by a column
or two does not start it over.  It is a weighted mean: plain sums of the level and its square, halved
whenever they hold ``2 * memory`` frames' weight (so the last 32-64 frames count, the older ones less),
with the weights' sum and sum of squares for the mean's noise (``n_eff = W1^2 / W2``).  Cost: three
passes over the frame's rows per frame, and the pattern itself every ``refresh`` frames (it changes
slowly): about 10 us a 1080-row frame on the project's VM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AmbientConfig:
    enabled: bool = True
    memory: int = 32  # frames the running average holds at least (sums halved at twice this weight)
    min_frames: int = 4  # frames averaged before a correction may act
    ratio: float = 2.5  # the pattern's power over the average's noise power, over the lit rows, to act
    keep_ratio: float = 1.5  # once acting, it goes on while the ratio stays above this (no flapping)
    max_shift: int = 8  # the ROI's columns may move this far (half its 16) and keep the average
    # the pattern's power at most this many times the rows' variance over frames: data that does not move
    # between frames (a waveform locked to the frame rate) would look like a pattern, and has no such variance
    max_power_share: float = 4.0
    refresh: int = 8  # frames a correction is used for before it is measured again (same ROI and fall-off;
    # fewer while the average holds under 64 frames)


@dataclass(frozen=True)
class AmbientCorrection:
    """What :meth:`AmbientPattern.correction` found for one frame."""

    offset: np.ndarray | None  # (ROI rows,) to subtract from every column of the compensated ROI; None: gate shut
    ratio: float  # the pattern's power over the average's noise power (0 while there is no average)
    frames: int  # frames in the average
    static: bool = False  # what stood out is most of the light's variation and it does not move: not corrected


NONE = AmbientCorrection(None, 0.0, 0)

#: frames a stream's start is held for to fill the average before they are decoded (the daemon's
#: ``--prime-frames``, ``FrameDecoder.prime``): 0.53 s at 30 fps
PRIME_FRAMES = 16


class AmbientPattern:
    """Running per-row light level and its spread, in frame rows; the pattern's correction from them."""

    def __init__(self, config: AmbientConfig | None = None):
        self.config = config or AmbientConfig()
        self.reset()

    def reset(self) -> None:
        self._s1: np.ndarray | None = None  # weighted sum of the level, per frame row
        self._s2: np.ndarray | None = None  # ... of its square
        self._tmp: np.ndarray | None = None
        self._w1 = 0.0  # sum of the frames' weights
        self._w2 = 0.0  # sum of their squares
        self._col0: int | None = None
        # the last measurement: the pattern in linear light per frame row (None: not taken out), what was found
        self._stored: tuple[np.ndarray | None, AmbientCorrection] | None = None
        self._measured_at = 0  # frames_seen when it was measured
        self.acting = False  # the last correction acted (the gate is open)
        self.frames_seen = 0  # frames added since the average last started

    def _keep(self, height: int, col0: int) -> bool:
        if self._s1 is None or self._s1.size != height or self._col0 is None:
            return False
        return abs(col0 - self._col0) <= self.config.max_shift

    def correction(self, height: int, col0: int, row0: int, lit: tuple[int, int], bg: float,
                   profile: np.ndarray) -> AmbientCorrection:
        """The offset to take out of the compensated ROI ``(pixels - bg) / profile`` of frame rows
        ``row0 .. row0 + len(profile)``, from the frames before this one; ``lit`` in ROI rows.  The pattern is
        what the fall-off ``profile`` (the preprocessor's fit to the light averaged over frames) leaves of
        the average.  It is measured again every ``refresh`` frames (every frame while the average is
        young) and kept in between in linear light per frame row, so a fall-off fitted again or a ROI
        that moves by a few rows only divides it anew."""
        cfg = self.config
        if not cfg.enabled or not self._keep(height, col0):
            self.acting = False
            return NONE
        # a young average improves fast: measured every frame up to 16, then every n/8 frames up to refresh
        every = max(1, min(cfg.refresh, self.frames_seen // 8))
        if self._stored is None or self.frames_seen - self._measured_at >= every:
            self._stored = self._measure(row0, lit, bg, profile)
            self._measured_at = self.frames_seen
            self.acting = self._stored[0] is not None
        pattern, c = self._stored
        if pattern is None:
            return c
        offset = pattern[row0 : row0 + profile.size] / profile
        return AmbientCorrection(offset.astype(np.float32, copy=False), c.ratio, c.frames)

    def _measure(self, row0: int, lit: tuple[int, int], bg: float,
                 profile: np.ndarray) -> tuple[np.ndarray | None, AmbientCorrection]:
        """The pattern in linear light per frame row (None: not taken out), and what was found."""
        cfg = self.config
        assert self._s1 is not None and self._s2 is not None
        rows = profile.size
        lo, hi = max(0, lit[0]), min(rows, lit[1])
        frames = self.frames_seen
        if hi - lo < 8 or frames < cfg.min_frames or self._w1 <= 0:
            return None, AmbientCorrection(None, 0.0, frames)
        w1, w2 = self._w1, self._w2
        n = hi - lo
        mean = self._s1[row0 + lo : row0 + hi] * (1.0 / w1)
        prof = profile[lo:hi].astype(np.float64)
        inv = 1.0 / prof
        level = (mean - bg) * inv
        pattern = level - float(np.add.reduce(level)) / n
        power = float(np.dot(pattern, pattern)) / n
        # the rows' variance over frames (unbiased for the weights), in the ROI's units, and the weighted
        # mean's: var / n_eff, n_eff = W1^2 / W2
        raw = self._s2[row0 + lo : row0 + hi] * (1.0 / w1) - mean * mean
        spread = max(float(np.dot(raw, inv * inv)) / n, 0.0)
        if w1 * w1 > w2:
            spread *= w1 * w1 / (w1 * w1 - w2)
        var_of_mean = spread * w2 / (w1 * w1)
        ratio = power / var_of_mean if var_of_mean > 0 else (float("inf") if power > 0 else 0.0)
        if not ratio >= (cfg.keep_ratio if self.acting else cfg.ratio) or not math.isfinite(power):
            return None, AmbientCorrection(None, ratio, frames)
        if power > cfg.max_power_share * spread:  # the "pattern" does not move: it is the data
            return None, AmbientCorrection(None, ratio, frames, static=True)
        # the measured pattern is the true one plus the average's noise: taking out (1 - 1/ratio) of it
        # leaves the least error (a Wiener weight: the pattern's share of the measured power)
        lin = np.zeros(self._s1.size)
        lin[row0 + lo : row0 + hi] = (1.0 - 1.0 / ratio) * pattern * prof
        return lin, AmbientCorrection(None, ratio, frames)

    def update(self, level: np.ndarray, col0: int, complete: bool = False) -> None:
        """Add one frame's per-row level (frame rows, linear light; NaN where a row is unusable, which then
        counts as the average so far).  ``complete``: the caller knows every value is finite."""
        h = level.size
        if not self._keep(h, col0):
            self.reset()
            self._s1, self._s2 = np.zeros(h), np.zeros(h)
            self._tmp = np.empty(h, dtype=level.dtype)
        assert self._s1 is not None and self._s2 is not None and self._tmp is not None
        self._col0 = col0
        x = level
        if not complete and not np.isfinite(x).all():
            fill = self._s1 / self._w1 if self._w1 > 0 else np.zeros(h)
            x = np.where(np.isfinite(x), x, fill)
        if x.dtype != self._tmp.dtype:
            self._tmp = np.empty(h, dtype=x.dtype)
        self._s1 += x
        np.multiply(x, x, out=self._tmp)
        self._s2 += self._tmp
        self._w1 += 1.0
        self._w2 += 1.0
        self.frames_seen += 1
        if self._w1 >= 2 * self.config.memory:  # the older frames count half from now on
            self._s1 *= 0.5
            self._s2 *= 0.5
            self._w1 *= 0.5
            self._w2 *= 0.25
