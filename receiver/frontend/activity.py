"""Is the source sending?  A modulation that stands out of the noise, measured from frame to frame.

A steadily lit source (the transmitter off, a lamp in view) or a source saturated flat is still
found and handed to the equalizers, and on noise alone the decoder finds what it looks for: with
18-bit packets a packet checks 12 known line bits (header, stuffed bits, trailer), and a frame holds
some hundred sync peaks, each tried at a few row offsets.  On the other camera model's captures of a
steady source (benchmarks/other_camera.py ``--extinction 1``: "off" as bright as "on") that published
49 packets in 1,560 frames, all of them false, and the calibration followed them.

The data is what differs between two frames of one source: the scene around it (the fall-off, a
static pattern, a soft edge) is the same in both, and the noise is new in each.  So the ROI's
columns are split into two groups that lie ``GAP`` columns apart (no demosaic or crosstalk reaches
across), and each frame's two group means are differenced against the previous frame's, row by row:

- their sum carries the data (common to the columns) and the noise;
- their difference carries the noise alone, in the same amount.

Both are high-passed to the chips' scale (a difference over a chip's rows, less its local mean over
four chips: what is left of a room light's flicker or a slow drift does not pass), and the ratio
of their mean squares is 1 on a steady source and grows with the data's swing over the noise.
It is pooled over recent frames (its spread on one frame is about +-0.2 on 900 rows).

Measured on the other camera model (IMX219 1080p, 12 frames each; ``docs/decoding.md``): steady
sources read 0.96-1.09 pooled; modulated ones at ESR 8.3 read 1.2 at 5 dB (where nothing decodes),
1.5 at 10 dB; at ESR 7 1.4 at 5 dB and 2.1 at 10 dB; below ESR 5 above 1.6 from 5 dB.  Frames are not
decoded while the pooled ratio stays under ``threshold`` (1.3), and once decoded they stay so down to
``keep`` (1.2), so that a modulated source at low SNR is not dropped where its ratio dips; a single frame far above it
(``burst``) is decoded at once, so a transmitter that starts is not waited for.  Once the ratio is
clearly high (``sure``) it is measured every ``every`` frames only: the measurement costs about
30 us a frame on the x86-64 VM of docs/speed.md.

The difference is the noise alone only where both groups see the source.  A source narrower than the ROI
(a small or far one) leaves a group, or both, on the background beside it, and then the difference carries
what the sum does: a 4-column source in the ROI's middle, sending, read 0.96, and every frame went
undecoded (docs/other_camera.md, finding 17).  So where either group's mean level over the lit rows is
under ``EVEN`` of the brightest column's, the groups move to the two ends of the source's lit columns
(``GAP`` apart still); where it lights fewer than ``GAP + 2`` columns the check cannot tell, says so
(:attr:`ActivityCheck.narrow`), and frames are not decoded: decoded anyway, such a source, sending, lost
packets and published a wrong one at ESR 7 (its 16-column ROI's SNR read 13 dB under its pixels'), and
steady it passed 13 false packets in 320 frames (finding 17).  ``--min-activity 0`` turns the check off.
"""

from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

GAP = 4  # columns between the two groups: FAR_LAGS[0] of receiver/frontend/snr.py
EVEN = 0.5  # each group's mean level, as a share of the brightest column's, for the check to measure


@dataclass(frozen=True)
class ActivityConfig:
    enabled: bool = True
    threshold: float = 1.3  # pooled ratio under which frames are not decoded
    # once frames are decoded, the pooled ratio down to which they stay decoded: a modulated source at low SNR
    # and ESR 6 (a 16-column ROI, 6 dB) reads 1.26-1.66 pooled, and frames left out where it dipped under 1.3
    # lost its packets; steady sources read 0.96-1.09 (docs/decoding.md)
    keep: float = 1.2
    burst: float = 2.0  # one frame's ratio at or above which it is decoded whatever the pool says
    sure: float = 2.0  # pooled ratio above which the ratio is measured every ``every`` frames only
    every: int = 8
    memory: int = 8  # frames pooled
    min_frames: int = 1  # ratios pooled before the check can stop decoding


def _chip_highpass(x: np.ndarray, lag: int) -> np.ndarray:
    """Of each row of ``x`` (k, samples): ``x[r + lag] - x[r]`` less its mean over the ``4 lag + 1`` differences
    around it, where that window lies inside (``4 lag`` fewer samples than the differences)."""
    d = x[:, lag:] - x[:, :-lag]
    k = 4 * lag + 1
    local = cv2.blur(d, (k, 1), borderType=cv2.BORDER_REPLICATE)  # OpenCV's box filter: 3x numpy's running sum
    return (d - local)[:, k // 2 : d.shape[1] - k // 2]


@functools.lru_cache(maxsize=16)
def _two_groups(m: int, a: int, b: int, g: int) -> np.ndarray:
    """(2, m): the means of two groups of ``g`` columns, from columns ``a`` and ``b``, summed and differenced, as
    one matrix product."""
    w = np.zeros((2, m), np.float32)
    w[:, a : a + g] = 1.0 / g
    w[0, b : b + g] = 1.0 / g
    w[1, b : b + g] = -1.0 / g
    return w


def _group_weights(m: int) -> np.ndarray:
    """:func:`_two_groups` of the ROI's first and last ``(m - GAP) // 2`` columns."""
    g = (m - GAP) // 2
    return _two_groups(m, 0, m - g, g)


def _layout(x: np.ndarray) -> tuple[np.ndarray | None, int, tuple[int, int], int]:
    """The groups for ``x`` (rows x columns): (weights (2, m), columns a group, (first column, columns a
    group) to compare layouts by, lit columns).  Both groups of :func:`_group_weights` where each sees the
    source; where one lies mostly off it (its mean level under ``EVEN`` of the brightest column's), two at
    the ends of the lit columns (those at half the brightest level or more); where those are too few for
    two groups ``GAP`` apart, weights None: the check cannot tell."""
    m = x.shape[1]
    w, g = _group_weights(m), (m - GAP) // 2
    if x.shape[0] == 0:
        return w, g, (0, g), m
    level = np.add.reduce(x, axis=0) / x.shape[0]  # each column's mean over the lit rows
    peak = float(np.maximum.reduce(level))
    if not peak > 0.0:
        return w, g, (0, g), m
    group_a, group_b = ((w[0] + w[1]) / 2 @ level, (w[0] - w[1]) / 2 @ level)  # each group's mean level
    if min(float(group_a), float(group_b)) >= EVEN * peak:
        return w, g, (0, g), m
    lit = (level >= 0.5 * peak).nonzero()[0]
    span = int(lit[-1] - lit[0] + 1)
    if span < 2 + GAP:
        return None, 0, (0, 0), int(lit.size)
    g = (span - GAP) // 2
    # two groups at the ends of the lit columns, GAP apart
    return _two_groups(m, int(lit[0]), int(lit[0]) + g + GAP, g), g, (int(lit[0]), g), int(lit.size)


class ActivityCheck:
    """Per frame (:meth:`update`): whether the source's rows carry a modulation that stands out of their noise."""

    def __init__(self, config: ActivityConfig | None = None):
        self.config = config or ActivityConfig()
        # the last frame's ((key, first frame row, rows), its (2, rows) group sum and difference, usable rows)
        self._prev: tuple[tuple, np.ndarray, np.ndarray | None] | None = None
        self._pool: deque[tuple[float, float]] = deque(maxlen=self.config.memory)
        self._since = 0  # frames since the last measurement
        self.last: float | None = None  # the last frame's own ratio
        # the ROI's noise variance per pixel read from the last ratio's denominator (the noise alone, frame to
        # frame, so a static texture over the source is not counted in it); None: not measured yet
        self.noise_var: float | None = None
        self._on = False  # the verdict once measured: frames decoded (hysteresis between ``keep`` and ``threshold``)
        # the last measured frame's source lit too few of the ROI's columns for two groups (then its frames are
        # not decoded): its lit columns' count, or None
        self.narrow: int | None = None

    def _due(self) -> bool:
        cfg = self.config
        pooled = self.pooled
        return pooled is None or pooled < cfg.sure or self._since >= cfg.every

    def update(self, pixels: np.ndarray, row0: int, lit: tuple[int, int], valid: np.ndarray | None,
               rows_per_chip: float, key: tuple) -> bool:
        """Take one frame's ROI (``pixels``: rows x columns, compensated; ``row0``: its first frame row;
        ``lit``: its lit rows; ``key``: what must match between two frames to compare them, e.g. the
        columns).  Returns whether the frame is to be decoded."""
        cfg = self.config
        self._since += 1
        m = pixels.shape[1]
        if not cfg.enabled or m < 2 * 2 + GAP:
            return True
        if self._prev is not None and self._prev[0][0] != key:
            # other columns (or binned): nothing to compare this frame with, and another noise; the verdict
            # stands until new ratios replace it in the pool
            self._prev, self.noise_var, self._since = None, None, 0
        if not self._due():
            return True
        self._since = 0
        lo, hi = max(0, lit[0]), min(pixels.shape[0], lit[1])
        x = pixels[lo:hi]
        weights, g, layout, lit_cols = _layout(x)
        self.narrow = lit_cols if weights is None else None
        if weights is None:  # too few lit columns for two groups: no difference is the noise alone, and on
            self._prev = None  # a steady source noise passes a packet now and then: not decoded (the log says why)
            return False
        # (2, rows): the groups' sum and difference (the ROI is finite: rows the preprocessor could not use hold 1.0)
        sd = (weights @ x.T).astype(np.float64)
        good = None if valid is None else np.asarray(valid[lo:hi], dtype=bool)
        first = row0 + lo
        prev, self._prev = self._prev, ((key, first, sd.shape[1], layout), sd, good)
        if prev is None or prev[0][3] != layout:  # (other groups: not to be compared)
            return self.open
        (_, pfirst, pn, _), psd, pgood = prev
        start, stop = max(first, pfirst), min(first + sd.shape[1], pfirst + pn)  # frame rows both frames hold
        lag = max(1, int(round(rows_per_chip)))
        if stop - start < 8 * lag:
            return self.open
        diff = sd[:, start - first : stop - first] - psd[:, start - pfirst : stop - pfirst]
        h = _chip_highpass(diff, lag)
        unusable = [g[start - at : stop - at] for g, at in ((good, first), (pgood, pfirst)) if g is not None]
        if unusable:  # rows a frame could not use: the high-passed rows that read them are left out
            bad = ~np.logical_and.reduce(unusable).astype(bool)
            # h[i] reads rows i .. i + 5 lag (a difference over lag rows, its mean over 4 lag + 1 of them)
            reach = np.convolve(bad, np.ones(5 * lag + 1), mode="full")[5 * lag :][: h.shape[1]]
            h = h[:, reach == 0]
        num, den = np.einsum("ij,ij->i", h, h).tolist()
        if not (np.isfinite(num) and np.isfinite(den)):
            return self.open
        if den <= 0.0:
            if num <= 0.0:  # the same rows as the last frame's: a repeated frame, or a source saturated flat
                if not np.any(x != x[0]):
                    self.last = 0.0
                    self.admit(0.0, 1.0)
                return self.open
            den = num * 1e-9
        # the denominator's rows: the two groups' mean difference (2 sigma^2 / g per pixel variance sigma^2),
        # differenced over frames (x 2), over ``lag`` rows (x 2) and less its mean over k of those (x (1 + lag / k^2))
        k = 4 * lag + 1
        self.noise_var = den / h.shape[1] * g / (8.0 * (1.0 + lag / k**2))
        self.last = num / den
        self.admit(num, den)
        return self.open or self.last >= cfg.burst

    def admit(self, num: float, den: float) -> None:
        """Pool one frame's powers (the ratio's numerator and denominator) and settle the verdict."""
        self._pool.append((num, den))
        self._on = self.open

    @property
    def pooled(self) -> float | None:
        """The ratio over the pool (its powers summed); None: not measured yet."""
        if not self._pool:
            return None
        num = sum(n for n, _ in self._pool)
        den = sum(d for _, d in self._pool)
        return num / den if den > 0 else 0.0

    @property
    def open(self) -> bool:
        """Whether frames are decoded now: True until ``min_frames`` ratios have been measured; then from a pooled
        ratio of ``threshold`` up, and while decoding, down to ``keep``."""
        pooled = self.pooled
        if pooled is None or len(self._pool) < self.config.min_frames:
            return True
        return pooled >= (min(self.config.keep, self.config.threshold) if self._on else self.config.threshold)
