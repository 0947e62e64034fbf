"""Mains flicker of the ambient light over the source, fitted in each frame and taken out.

Room lights flicker at twice the mains frequency (100 Hz on 50 Hz mains, 120 Hz on 60 Hz). Ambient
light on the diffuser then adds to the source's rows a sinusoid in the row's time: rows are read one
row period apart, so a frame of 1080 rows at 18.9 us spans about two of its periods (529 rows at
100 Hz), and its phase moves from frame to frame (30 fps is 3 1/3 flicker periods).  The smooth
fall-off fit, averaged over frames, cannot follow it, and at long exposures it is as large as the
data's swing (docs/other_camera.md, finding 10).

The frequency is known from the physics and the rows' times from the row period, so each frame's
flicker is two numbers: the sine's and the cosine's weights, fitted by least squares to the ROI's lit
rows (with a constant) at 100 and at 120 Hz.  Manchester data has almost no power at a period of some
50 bits, so the fit takes little of the data.  The frequency that explains more is taken out, only
where its weights stand out of their own noise (a chi-square over the residual's variance, made
conservative for rows that share a chip), and once found, while they stay above a quarter of that
bar (a room light does not stop between frames): on a steady scene nothing changes.

The flicker's depth follows the ambient light's level over the rows (a textured scene around the
source: more light, more flicker).  A depth fitted in each frame (a quadratic was tried) takes more
of the data and lost more packets; it is measured over the frames instead (:class:`FlickerDepth`),
and used where it stands out of its own noise.  The preprocessor also gives the ambient pattern's
average each frame less its fitted flicker (receiver/frontend/preprocess.py), and the daemon's
start-up hold keeps the held frames' averaged light profile where they flickered.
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
    # once found, it is taken out while the chi-square stays at least this (a quarter of min_chi2, where the
    # steady-scene count below starts): the room light does not stop between frames, but at half depth and
    # long exposures its chi-square wanders between 13 and 41 (the other camera model, ESR 8)
    keep_chi2: float = 7.5
    min_periods: float = 0.5  # the lit rows must span this much of a flicker period
    # on a steady scene (steady_frames fits in a row with a chi-square under a quarter of min_chi2) the fit
    # runs every idle_every frames: room lights that come on are found within as many frames
    idle_every: int = 4
    steady_frames: int = 8
    # the flicker's depth over the rows (:class:`FlickerDepth`), measured over this many frames' weight at
    # most (about 17 s at 30 fps: the scene around the source is taken to hold that long); 0: off
    depth_memory: int = 512


class FlickerFit:
    """Per frame: the mains flicker in the ROI's rows, if it stands out (:meth:`fit`)."""

    def __init__(self, config: FlickerConfig | None = None):
        self.config = config or FlickerConfig()
        self._bases: dict[tuple, tuple] = {}
        self.last: tuple[float, float, float] | None = None  # (rate, amplitude, chi2) of the last frame taken out
        self._quiet = 0  # frames to skip: the scene has been steady
        self._steady = 0  # fits in a row that found no trace of flicker
        self.acting = False  # the last fit took the flicker out at min_chi2 or, going on, at keep_chi2
        self.depth = FlickerDepth(self.config.depth_memory)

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
            rows_per_chip: float, columns: int | None = None) -> np.ndarray | None:
        """The flicker to subtract from each ROI row of the row signal ``y`` (the compensated ROI's column
        mean), or None.  ``lit``: the ROI's lit rows; ``row0``: the ROI's first frame row; ``columns``: the
        ROI's first column (its depth over the rows is the ambient light's in those columns)."""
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
                best = (chi2, rate, (ws, wc), full, coef[0])
        if best is None or best[0] < 0.25 * cfg.min_chi2:
            self._steady += 1
            if self._steady >= cfg.steady_frames:  # steady for a while: look every idle_every frames
                self._quiet = max(cfg.idle_every - 1, 0)
        else:
            self._steady = 0
        if best is None or best[0] < (cfg.keep_chi2 if self.acting else cfg.min_chi2):
            self.acting = False
            return None
        self.acting = True
        chi2, rate, (ws, wc), full, c0 = best
        self.last = (rate, math.hypot(ws, wc), chi2)
        g = ws * full[0] + wc * full[1]
        if cfg.depth_memory > 0:
            shaped = self.depth.shape(y, g, c0, lo, hi, row0, idx, columns)
            if shaped is not None:
                return shaped
        return g.astype(np.float32)


class FlickerDepth:
    """The flicker's depth over the frame's rows, measured over the frames it was found in.

    The flicker is the ambient light's, and a row that holds more ambient light (a textured scene behind
    or on the diffuser) flickers more: in the row signal, ``y - c = depth(row) g(row) + data``, with ``g``
    the frame's fitted sinusoid.  The sinusoid alone left about a fifth of the flicker in on the other
    camera model's textured scene, and lost packets at ESR 8 (docs/other_camera.md, finding 11).  The
    depth is the regression of ``y - c`` on ``g``, row by row, over the frames (the flicker's phase moves
    from frame to frame and the data averages out), with its noise from the residual's power: each row's
    measured depth is taken by its Wiener weight (the rows' spread of the depth over its own noise), so
    on a scene without texture, and while few frames are in, it stays near the plain sinusoid.  The
    sums fade over ``memory`` frames' weight and start again when the ROI moves to other columns."""

    MIN_FRAMES = 8  # frames' weight in (the older ones faded) before a depth is used
    RATIO = 2.0  # the depth's power over the rows at least this many times its noise's, to be used

    def __init__(self, memory: int = 512):
        self.memory = max(1, int(memory))
        self.reset()

    def reset(self) -> None:
        self._num: np.ndarray | None = None  # sum of (y - c) g per frame row
        self._den: np.ndarray | None = None  # sum of g^2
        self._res = 0.0  # sum of the frames' mean residual power
        self._frames = 0.0  # their weight
        self._key: int | None = None

    def shape(self, y: np.ndarray, g: np.ndarray, c0: float, lo: int, hi: int, row0: int, idx: slice,
              key: int | None = None) -> np.ndarray | None:
        """Add this frame and return the flicker to take out of it, ``k g(row) depth(row)`` with ``k``
        refitted on the rows read (``idx``), or None while nothing is measured beyond the sinusoid."""
        end = row0 + y.size
        if key != self._key:  # other columns: other ambient light
            self.reset()
            self._key = key
        if self._num is None or self._den is None or self._num.size < end:  # first frame, or more rows
            num, den = np.zeros(end), np.zeros(end)
            if self._num is not None and self._den is not None:
                num[: self._num.size], den[: self._den.size] = self._num, self._den
            self._num, self._den = num, den
        fade = 1.0 - 1.0 / self.memory
        if self._frames > 0:
            self._num *= fade
            self._den *= fade
            self._res *= fade
            self._frames *= fade
        gl = g[lo:hi]
        z = y[lo:hi] - c0
        self._num[row0 + lo : row0 + hi] += z * gl
        self._den[row0 + lo : row0 + hi] += gl * gl
        r = z - gl
        self._res += float(r @ r) / max(r.size, 1)
        self._frames += 1.0
        num, den = self._num[row0:end], self._den[row0:end]
        top = float(np.max(den)) if den.size else 0.0
        if not top > 0 or self._frames < self.MIN_FRAMES:
            return None
        ok = den > 0.25 * top  # rows seen in enough of the frames
        depth = num[ok] / den[ok] - 1.0
        noise = (self._res / self._frames) / den[ok]  # each row's depth's variance
        power, mean_noise = float(np.mean(depth * depth)), float(np.mean(noise))
        if not power >= self.RATIO * mean_noise or not math.isfinite(power):
            return None  # no depth stands out of its noise: the plain sinusoid
        signal = power - mean_noise
        shaped = g.astype(np.float64)
        shaped[ok] *= 1.0 + signal / (signal + noise) * depth
        sh, yr = shaped[idx], y[idx]
        n = sh.size
        a = float(sh @ sh) - float(np.sum(sh)) ** 2 / n
        if not a > 0:
            return None
        k = (float(sh @ yr) - float(np.sum(sh)) * float(np.sum(yr)) / n) / a
        if not math.isfinite(k) or not np.isfinite(shaped).all():
            return None
        return (k * shaped).astype(np.float32)
