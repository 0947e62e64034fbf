"""Exposure and chip-timing self-calibration from the frames themselves.

Real sensors round the exposure to whole rows, a transmitter's clock drifts and
the declared figures may simply be wrong.  Every frame carries the answer: the
rows are the chip waveform seen through a rectangular window of the true
exposure (:mod:`receiver.phy.exposure`), and the window's length and the chip
period shape the signal in ways a gain and an offset cannot mimic.

Per frame (:func:`measure_timing`):

1. detect the bits with the MLSE detector at the current timing (its own
   coarse-to-fine phase search);
2. decision-directed Gauss-Newton least squares of the exposure model
   ``y = g * integrate_rows(chips; c0, P, E) + o`` over the exposure ``E``, the
   chip period ``P``, the phase ``c0`` (all in rows) and ``g``, ``o``, with
   numeric derivatives of the exact model; the fit's covariance
   ``s^2 (J^T J)^-1`` gives each estimate's standard error;
3. re-detect at the new timing and fit again (decisions improve as the timing
   does); two or three rounds converge from a 10-20 % error.

On the first frame (or after a lost track) a coarse grid over the exposure
(declared value +-25 %) picks the starting point by the Viterbi path metric,
so a declared exposure that is far off cannot trap the fit.

Across frames (:class:`ExposureCalibrator`) the exposure and the chip period
are tracked by a scalar Kalman filter each (random walk, measurement variance
from the fit); a run of measurements far outside the track restarts it (the
camera's exposure changed).  The phase is per frame: frames are not
synchronous with the transmitter.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace

import numpy as np

from receiver.phy import exposure as expo
from receiver.types import RoiSignal
from receiver.equalizers.mlse import Channel, MlseConfig, MlseEqualizer
from receiver.frontend.columns import combine_columns
from receiver.phy.link import LinkParams

__all__ = ["CalibrationEstimate", "TimingFit", "ExposureCalibrator", "fit_timing", "measure_timing"]

_TINY = 1e-12
SCAN_STEP = 0.05  # relative exposure step of the first frame's scan
# The scan keeps only exposures whose fit has the LED's "off" level above -OFF_LEVEL_FLOOR x the signal's
# mean.  An exposure at a Manchester null (whole bits) leaves the model almost no swing; the fit then
# explains the rows with a gain several times too large and an "off" level far below zero (negative
# light), and its path metric can beat the true exposure's (benchmarks/other_camera.py: true 785 us,
# declared 628 us, the scan chose 565 us, a 3-bit null, with "off" at -1.5x the mean; the true one had
# -0.17x).
OFF_LEVEL_FLOOR = 0.5


@dataclass(frozen=True)
class TimingFit:
    """One frame's measurement (rows)."""

    exposure_rows: float
    chip_period_rows: float
    chip_start: float
    gain: float
    offset: float
    exposure_se: float  # standard errors from the fit
    chip_period_se: float
    chip_start_se: float
    noise_std: float  # rms residual per row
    rows_used: int
    bits: int


@dataclass(frozen=True)
class CalibrationEstimate:
    """The calibrator's current belief.

    ``phase`` is the start of a bit (its first chip), in rows relative to the
    start of the exposure window of the last ROI's row 0 (in ``(-2P, 0]``);
    ``phase_frame_row`` is the same time in stored-frame rows.
    """

    exposure_us: float
    chip_period_rows: float
    phase: float
    confidence: float  # 0..1, from the tracked relative uncertainty of the exposure
    row_period_us: float
    exposure_std_us: float
    chip_period_std_rows: float
    phase_frame_row: float
    frames: int  # frames that contributed
    frame_exposure_us: float | None = None  # this frame's own measurement (None if it gave none)
    warnings: tuple[str, ...] = field(default_factory=tuple)

    @property
    def exposure_rows(self) -> float:
        return self.exposure_us / self.row_period_us

    @property
    def symbol_us(self) -> float:
        return self.chip_period_rows * self.row_period_us

    @property
    def link(self) -> LinkParams:
        return LinkParams(self.row_period_us, self.exposure_us, self.symbol_us)

    def to_dict(self) -> dict:
        return {
            "exposure_us": round(self.exposure_us, 3),
            "exposure_std_us": round(self.exposure_std_us, 3),
            "symbol_us": round(self.symbol_us, 4),
            "chip_period_rows": round(self.chip_period_rows, 5),
            "chip_period_std_rows": round(self.chip_period_std_rows, 5),
            "phase_rows": round(self.phase, 3),
            "confidence": round(self.confidence, 3),
            "frames": self.frames,
        }


# --------------------------------------------------------------------------------------
# one frame
# --------------------------------------------------------------------------------------
def fit_timing(y: np.ndarray, valid: np.ndarray, chips: np.ndarray, exposure_rows: float,
               chip_period_rows: float, chip_start: float, gain: float, offset: float,
               iterations: int = 4, fit_period: bool = True) -> TimingFit | None:
    """Gauss-Newton fit of (E, P, c0, g, o) to ``y`` given decided ``chips`` (bit 0 at ``chip_start``)."""
    y = np.asarray(y, dtype=np.float64)
    n = y.size
    t = np.arange(n, dtype=np.float64)
    lv = np.asarray(chips, dtype=np.float64)
    nb = lv.size // 2
    e, p, c0, g, o = map(float, (exposure_rows, chip_period_rows, chip_start, gain, offset))
    np_ = 5 if fit_period else 4
    cov: np.ndarray | None = None
    sse = float("nan")
    used = 0
    for _ in range(iterations):
        # rows whose windows lie inside the decided bits with a margin of one bit on each side
        inner = valid & (t >= c0 + 2 * p) & (t + e <= c0 + 2 * p * (nb - 1))
        used = int(inner.sum())
        if used < 3 * np_:
            return None
        ti, yi = t[inner], y[inner]
        h = np.array([1e-3 * e, 1e-3, 1e-4 * p])
        # model and forward differences for E, c0, P in one batched call of the exact integrator
        es = np.array([e, e + h[0], e, e])
        cs = np.array([c0, c0, c0 + h[1], c0])
        ps = np.array([p, p, p, p + h[2]])
        # integrate_rows takes one chip start/period/exposure: evaluate each variant separately
        m = np.stack([expo.integrate_rows(lv, cs[k], ps[k], ti, es[k]) for k in range(4)])
        d = (m[1:] - m[0]) / h[:, None]  # dm/dE, dm/dc0, dm/dP
        cols = [g * d[0], g * d[1]] + ([g * d[2]] if fit_period else []) + [m[0], np.ones_like(ti)]
        jac = np.stack(cols, axis=1)
        r = yi - (g * m[0] + o)
        jtj = jac.T @ jac
        try:
            step = np.linalg.solve(jtj + 1e-12 * np.eye(np_) * np.trace(jtj), jac.T @ r)
        except np.linalg.LinAlgError:
            return None
        # keep the step sane: at most 10 % of the exposure, half a chip of phase, 1 % of the period
        de = float(np.clip(step[0], -0.1 * e, 0.1 * e))
        dc = float(np.clip(step[1], -0.5 * p, 0.5 * p))
        dp = float(np.clip(step[2], -0.01 * p, 0.01 * p)) if fit_period else 0.0
        e, c0, p = e + de, c0 + dc, p + dp
        g, o = g + float(step[-2]), o + float(step[-1])
        if e <= 0 or p <= 0 or not all(map(math.isfinite, (e, c0, p, g, o))):
            return None
        sse = float((r * r).sum())
        try:
            cov = np.linalg.inv(jtj)
        except np.linalg.LinAlgError:
            return None
        if abs(de) < 1e-5 * e and abs(dc) < 1e-5 and abs(dp) < 1e-7 * p:
            break
    if cov is None:  # no iteration ran
        return None
    s2 = sse / max(used - np_, 1)
    se = np.sqrt(np.maximum(np.diag(cov) * s2, 0.0))
    return TimingFit(e, p, c0, g, o, float(se[0]), float(se[2]) if fit_period else 0.0, float(se[1]),
                     math.sqrt(s2), used, nb)


def measure_timing(y: np.ndarray, valid: np.ndarray | None, exposure_rows: float, chip_period_rows: float,
                   rounds: int = 3, search: float = 0.0, fit_period: bool = True,
                   detector: MlseEqualizer | None = None) -> TimingFit | None:
    """Measure one frame's exposure, chip period and phase (rows) from its combined row signal.

    ``search`` > 0 first scans exposures over ``(1 +- search) * exposure_rows``
    (steps of ``SCAN_STEP``, 5 %) by the Viterbi path metric.
    """
    y = np.asarray(y, dtype=np.float64)
    v = np.ones(y.size, dtype=bool) if valid is None else np.asarray(valid, dtype=bool) & np.isfinite(y)
    y = np.where(np.isfinite(y), y, 0.0)
    det = detector or MlseEqualizer(MlseConfig(iterations=1))
    e, p = float(exposure_rows), float(chip_period_rows)
    if search > 0:
        e = _scan_exposure(det, y, v, e, p, search)
    res = det.detect_signal(y, Channel(e, p), v)
    if res.bits.size < 6:
        return None
    fit = None
    for _ in range(rounds):
        f = fit_timing(y, v, res.chips, res.exposure_rows, res.chip_period_rows, res.chip_start,
                       res.gain, res.offset, fit_period=fit_period)
        if f is None:
            break
        fit = f
        c0 = f.chip_start - 2 * f.chip_period_rows * math.ceil(f.chip_start / (2 * f.chip_period_rows) - 1e-9)
        res = det.detect_signal(y, Channel(f.exposure_rows, f.chip_period_rows, c0, f.gain, f.offset), v)
    if fit is not None:
        c0 = res.chip_start
        fit = replace(fit, chip_start=c0)
    return fit


def _scan_exposure(det: MlseEqualizer, y, v, e, p, search) -> float:
    m = min(y.size, max(det.config.search_rows, int(40 * p + 2 * e)))
    ys, vs = y[:m], v[:m]
    # 5 % steps: the Gauss-Newton fit that follows converges from 10-20 % off, so the best grid point
    # (at most 2.5 % off) is a safe start; 2.5 % steps cost twice the Viterbi passes for nothing
    grid = e * (1.0 + np.arange(-search, search + 1e-9, SCAN_STEP))
    level = abs(float(np.mean(ys[vs]))) if vs.any() else 0.0
    best, best_e = float("inf"), e  # the best physical hypothesis
    any_best, any_e = float("inf"), e  # the best of all, if none is physical
    for ek in grid:
        try:
            res = det.detect_signal(ys, Channel(float(ek), p), vs)
        except ValueError:  # too long a memory for the detector
            continue
        if not res.bits.size:
            continue
        if res.path_metric < any_best:
            any_best, any_e = res.path_metric, float(ek)
        if res.offset >= -OFF_LEVEL_FLOOR * level and res.path_metric < best:
            best, best_e = res.path_metric, float(ek)
    return best_e if math.isfinite(best) else any_e


# --------------------------------------------------------------------------------------
# across frames
# --------------------------------------------------------------------------------------
class _Track:
    """Scalar random-walk Kalman filter with a restart after repeated outliers."""

    def __init__(self, q_rel: float, gate: float = 6.0, restart_after: int = 3):
        self.x: float | None = None
        self.var = 0.0
        self.q_rel = q_rel
        self.gate = gate
        self.restart_after = restart_after
        self.outliers = 0
        self.pending: float | None = None

    def update(self, z: float, r: float) -> bool:
        if self.x is None:
            self.x, self.var = z, r
            return True
        var = self.var + (self.q_rel * self.x) ** 2
        if abs(z - self.x) > self.gate * math.sqrt(var + r):
            self.outliers += 1
            self.pending = z
            if self.outliers >= self.restart_after:
                self.x, self.var, self.outliers = z, r, 0
                return True
            self.var = var
            return False
        self.outliers = 0
        k = var / (var + r)
        self.x += k * (z - self.x)
        self.var = (1 - k) * var
        return True


class ExposureCalibrator:
    """Tracks the true exposure and chip period over frames.

    Args:
        link: the declared link (row period taken as exact; exposure and chip
            time are starting points).
        search: relative exposure range scanned on the first frame (0 = trust
            the declared value as a starting point).
        fit_period: also estimate the chip period (transmitter clock).
        every: measure every ``every``-th update only (the others return the
            current estimate at no cost).
        min_rows: frames with fewer valid ROI rows are not measured.
        warmup: the first ``warmup`` updates are all measured (then every ``every``-th), so that a
            sparse schedule still converges within a few frames.

    Use: ``est = cal.update(roi)`` per frame; ``est.link`` (or ``cal.link``) is the calibrated
    timing for any equalizer; ``MlseEqualizer(calibrator=cal)`` does both itself.
    """

    def __init__(self, link: LinkParams, search: float = 0.25, fit_period: bool = True, every: int = 1,
                 min_rows: int = 64, q_exposure: float = 1e-3, q_period: float = 1e-4, warmup: int = 0):
        self.declared = link
        self.warmup = max(int(warmup), 0)
        self.search = float(search)
        self.fit_period = fit_period
        self.every = max(int(every), 1)
        self.min_rows = int(min_rows)
        self._e = _Track(q_exposure)
        self._p = _Track(q_period)
        self._n_updates = 0
        self.frames = 0
        self.last_fit: TimingFit | None = None
        self._phase = 0.0
        self._phase_frame = 0.0
        self._detector = MlseEqualizer(MlseConfig(iterations=1))
        self._estimate: CalibrationEstimate | None = None

    # -- state -----------------------------------------------------------------
    @property
    def estimate(self) -> CalibrationEstimate:
        ts = self.declared.row_period_us
        e_rows = self._e.x if self._e.x is not None else self.declared.exposure_rows
        p_rows = self._p.x if self._p.x is not None else self.declared.rows_per_chip
        e_sd = math.sqrt(self._e.var) if self._e.x is not None else 0.1 * e_rows
        p_sd = math.sqrt(self._p.var) if self._p.x is not None else 0.01 * p_rows
        rel = e_sd / max(e_rows, _TINY)
        return CalibrationEstimate(
            exposure_us=e_rows * ts, chip_period_rows=p_rows, phase=self._phase,
            confidence=float(1.0 / (1.0 + (rel / 0.01) ** 2)) if self.frames else 0.0,
            row_period_us=ts, exposure_std_us=e_sd * ts, chip_period_std_rows=p_sd,
            phase_frame_row=self._phase_frame, frames=self.frames,
        )

    @property
    def link(self) -> LinkParams:
        """The declared link with the calibrated exposure and chip time (the declared one before any frame)."""
        return self.estimate.link if self.frames else self.declared

    # -- measuring -----------------------------------------------------------------
    def update(self, signal: RoiSignal | np.ndarray, valid: np.ndarray | None = None, row0: int = 0) -> CalibrationEstimate:
        """Measure one frame (a RoiSignal, a (rows, M) pixel array or a combined (rows,) signal)."""
        self._n_updates += 1
        if isinstance(signal, RoiSignal):
            pixels = np.asarray(signal.pixels, dtype=np.float64)
            v = np.asarray(signal.valid, dtype=bool)
            row0 = signal.row0
        else:
            pixels = np.asarray(signal, dtype=np.float64)
            if pixels.ndim == 1:
                pixels = pixels[:, None]
            if pixels.ndim != 2:
                raise ValueError(f"calibration input must be a RoiSignal, (rows,) or (rows, columns); got {pixels.shape}")
            v = np.ones(pixels.shape[0], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
        if not self.due(self._n_updates):
            return self.estimate
        return self._measure(pixels, v, row0)

    def due(self, n: int) -> bool:
        """Whether the ``n``-th update (from 1) is measured under this calibrator's schedule."""
        return n <= self.warmup or (n - 1) % self.every == 0

    def measure(self, signal: RoiSignal) -> CalibrationEstimate:
        """Measure this frame now, whatever the schedule (``BackgroundCalibration`` keeps the schedule)."""
        return self._measure(np.asarray(signal.pixels, dtype=np.float64), np.asarray(signal.valid, dtype=bool),
                             signal.row0)

    def _measure(self, pixels: np.ndarray, v: np.ndarray, row0: int) -> CalibrationEstimate:
        v = v & np.all(np.isfinite(pixels), axis=1)
        if v.sum() < self.min_rows:
            return replace(self.estimate, warnings=(f"calibration: only {int(v.sum())} valid rows, frame not measured",))
        pixels = np.where(np.isfinite(pixels), pixels, 0.0)
        y, _ = combine_columns(pixels, v)
        cur = self.estimate
        first = self._e.x is None  # scan the exposure on the first frame only
        # after an outlier the exposure may have changed: start from the outlying measurement
        start = self._e.pending if self._e.outliers > 0 and self._e.pending else cur.exposure_rows
        try:
            fit = measure_timing(y, v, start, cur.chip_period_rows,
                                 search=self.search if first else 0.0, fit_period=self.fit_period,
                                 detector=self._detector)
        except ValueError as exc:
            return replace(cur, warnings=(f"calibration: {exc}",))
        if fit is None or not (fit.exposure_se > 0 and math.isfinite(fit.exposure_se)):
            return replace(cur, warnings=("calibration: the frame gave no timing measurement",))
        self.last_fit = fit
        ok = self._e.update(fit.exposure_rows, fit.exposure_se ** 2 + (1e-4 * fit.exposure_rows) ** 2)
        if self.fit_period:
            self._p.update(fit.chip_period_rows, fit.chip_period_se ** 2 + (1e-6 * fit.chip_period_rows) ** 2)
        self._phase = fit.chip_start
        self._phase_frame = row0 + fit.chip_start
        self.frames += 1
        warn = () if ok else (f"calibration: this frame's exposure {fit.exposure_rows * cur.row_period_us:.1f} us "
                              f"is far from the track; not used",)
        return replace(self.estimate, frame_exposure_us=fit.exposure_rows * cur.row_period_us, warnings=warn)


class BackgroundCalibration:
    """Runs an :class:`ExposureCalibrator`'s measurements on a worker thread, off the frame path.

    A live camera cannot wait for a measurement (the first one scans the exposure: over 100 ms on a
    1,080-row ROI): each frame ``update`` returns the latest published estimate at once and, when the
    schedule says the frame is due and the worker is idle, hands the worker a copy of the ROI. A due
    frame that finds the worker busy is not measured (counted in ``skipped``). Replay decodes keep
    the synchronous calibrator, so that their output does not depend on timing.
    """

    def __init__(self, calibrator: ExposureCalibrator):
        self.calibrator = calibrator
        self.latest: CalibrationEstimate = calibrator.estimate
        self.n = 0
        self.skipped = 0
        self.measured = 0
        self._idle = threading.Event()  # clear while a measurement runs: at most one at a time
        self._idle.set()

    @property
    def declared(self) -> LinkParams:
        return self.calibrator.declared

    @property
    def frames(self) -> int:
        return self.latest.frames

    def update(self, roi: RoiSignal) -> CalibrationEstimate:
        self.n += 1
        est = self.latest  # this frame decodes with what was known before it (never waits for its own)
        if self.calibrator.due(self.n):
            if not self._idle.is_set():
                self.skipped += 1
            else:
                self._idle.clear()
                copy = RoiSignal(pixels=np.array(roi.pixels, dtype=np.float32, copy=True), row0=roi.row0,
                                 link=roi.link, valid=np.array(roi.valid, copy=True), lit=roi.lit)
                threading.Thread(target=self._run, args=(copy,), name="occ-calibration", daemon=True).start()
        return est

    def _run(self, roi: RoiSignal) -> None:
        try:
            est = self.calibrator.measure(roi)
            self.latest = est  # one reference: the frame path reads either the old or the new estimate
            self.measured += 1
        except Exception as e:  # a failed measurement must not end the daemon; the estimate stays
            self.latest = replace(self.latest, warnings=(f"calibration: {type(e).__name__}: {e}",))
        finally:
            self._idle.set()

    def wait(self, timeout: float = 10.0) -> bool:
        """Wait until no measurement runs (tests; a stop). True if idle."""
        return self._idle.wait(timeout)
