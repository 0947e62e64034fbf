"""Mains flicker of the ambient light over the source, fitted in each frame and taken out.

Room lights flicker at twice the mains frequency (100 Hz on 50 Hz mains, 120 Hz on 60 Hz). Ambient
light on the diffuser then adds to the source's rows a sinusoid in the row's time: rows are read one
row period apart, so a frame of 1080 rows at 18.9 us spans about two of its periods (529 rows at
100 Hz), and its phase moves from frame to frame (30 fps is 3 1/3 flicker periods).  The smooth
fall-off fit, averaged over frames, cannot follow it, and at long exposures it is as large as the
data's swing (docs/other_camera.md, finding 10).

The frequency is known from the physics and the rows' times from the row period, so each frame's
flicker is two numbers: the sine's and the cosine's weights, fitted by least squares to the ROI's lit
rows (with a constant) at 100 and at 120 Hz.  (A depth that varies over the rows, as the ambient
light on the diffuser does, was tried as a quadratic: it took more of the data and lost more
packets.)  Manchester data has almost no power at a period of some 50 bits, so the fit takes little
of the data.  The frequency that explains more is taken out, only where its weights stand out of
their own noise (a chi-square over the residual's variance, made conservative for rows that share a
chip): on a steady scene nothing changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FlickerConfig:
    enabled: bool = True
    rates_hz: tuple[float, ...] = (100.0, 120.0)  # twice 50 and 60 Hz mains
    min_chi2: float = 30.0  # the weights' significance (2 degrees of freedom) to take the flicker out
    min_periods: float = 0.5  # the lit rows must span this much of a flicker period
    # on a steady scene (steady_frames fits in a row with a chi-square under a quarter of min_chi2) the fit
    # runs every idle_every frames: room lights that come on are found within as many frames
    idle_every: int = 4
    steady_frames: int = 8


class FlickerFit:
    """Per frame: the mains flicker in the ROI's rows, if it stands out (:meth:`fit`)."""

    def __init__(self, config: FlickerConfig | None = None):
        self.config = config or FlickerConfig()
        self._bases: dict[tuple, tuple] = {}
        self.last: tuple[float, float, float] | None = None  # (rate, amplitude, chi2) of the last frame taken out
        self._quiet = 0  # frames to skip: the scene has been steady
        self._steady = 0  # fits in a row that found no trace of flicker

    def due(self) -> bool:
        """Whether this frame is fitted (a steady scene is fitted every ``idle_every`` frames)."""
        if self._quiet > 0:
            self._quiet -= 1
            self.last = None
            return False
        return self.config.enabled

    STEP = 4  # the fit reads every 4th lit row: the flicker is smooth over hundreds of rows

    def _basis(self, row0: int, lo: int, hi: int, rows: int, row_period_us: float):
        key = (row0, lo, hi, rows, round(row_period_us, 6))
        b = self._bases.get(key)
        if b is None:
            if len(self._bases) > 32:
                self._bases.clear()
            idx = slice(lo, hi, self.STEP)
            m = len(range(lo, hi, self.STEP))
            per_rate = []
            waves = [np.ones(m)]  # the constant, then each rate's sine and cosine on the rows read
            for rate in self.config.rates_hz:
                w = 2.0 * math.pi * rate * 1e-6 * row_period_us
                t = (row0 + np.arange(rows)) * w
                full = np.stack([np.sin(t), np.cos(t)])  # (2, rows)
                waves += [full[0, idx], full[1, idx]]
                x = np.stack([waves[0], waves[-2], waves[-1]])  # this rate's basis
                inv = np.linalg.inv(x @ x.T)
                # the weights' covariance is var * inv[1:, 1:]; its inverse gives their chi-square
                prec = np.linalg.inv(inv[1:, 1:])
                periods = (hi - lo) * row_period_us * 1e-6 * rate
                per_rate.append((rate, tuple(map(tuple, inv.tolist())), tuple(map(tuple, prec.tolist())), full,
                                 periods))
            b = self._bases[key] = (idx, m, np.ascontiguousarray(np.stack(waves)), per_rate)
        return b

    def fit(self, y: np.ndarray, lit: tuple[int, int], row0: int, row_period_us: float,
            rows_per_chip: float) -> np.ndarray | None:
        """The flicker to subtract from each ROI row of the row signal ``y`` (the compensated ROI's column
        mean), or None.  ``lit``: the ROI's lit rows; ``row0``: the ROI's first frame row."""
        cfg = self.config
        self.last = None
        rows = y.size
        lo, hi = max(0, lit[0]), min(rows, lit[1])
        if not cfg.enabled or hi - lo < 16 * self.STEP:
            return None
        idx, n, waves, per_rate = self._basis(row0, lo, hi, rows, row_period_us)
        yl = y[idx]
        yy = float(yl @ yl)
        if not math.isfinite(yy):
            return None
        xy_all = (waves @ yl).tolist()  # the data against 1 and each rate's sine and cosine
        # rows within a chip (and an exposure) share their data: one sample a chip
        inflate = max(1.0, rows_per_chip / self.STEP)
        best = None
        for k, (rate, inv, prec, full, periods) in enumerate(per_rate):
            if periods < cfg.min_periods:
                continue
            xy = (xy_all[0], xy_all[1 + 2 * k], xy_all[2 + 2 * k])
            coef = [inv[i][0] * xy[0] + inv[i][1] * xy[1] + inv[i][2] * xy[2] for i in range(3)]
            # the residual's sum of squares, by the normal equations
            rss = yy - (coef[0] * xy[0] + coef[1] * xy[1] + coef[2] * xy[2])
            var = max(rss, 0.0) / max(n - 3, 1) * inflate
            if var <= 0:
                continue
            ws, wc = coef[1], coef[2]
            chi2 = (ws * (prec[0][0] * ws + prec[0][1] * wc) + wc * (prec[1][0] * ws + prec[1][1] * wc)) / var
            if best is None or chi2 > best[0]:
                best = (chi2, rate, (ws, wc), full)
        if best is None or best[0] < 0.25 * cfg.min_chi2:
            self._steady += 1
            if self._steady >= cfg.steady_frames:  # steady for a while: look every idle_every frames
                self._quiet = max(cfg.idle_every - 1, 0)
        else:
            self._steady = 0
        if best is None or best[0] < cfg.min_chi2:
            return None
        chi2, rate, (ws, wc), full = best
        self.last = (rate, math.hypot(ws, wc), chi2)
        return (ws * full[0] + wc * full[1]).astype(np.float32)
