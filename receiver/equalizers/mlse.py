"""Maximum-likelihood sequence detection over the known exposure filter.

Each row of a rolling-shutter frame records the mean of the LED waveform over
its exposure window ``[i*Ts, i*Ts + t_exp)`` (paper Eq. 1-3, implemented once in
:mod:`receiver.phy.exposure`).  With the row period, exposure and chip time known,
the frame is a short, known ISI channel over Manchester chips plus white noise,
and the Viterbi algorithm over *data bits* is the optimal sequence detector:

    y_i = gain * sum_k W[i, k] * chip_k + offset + noise_i

``W`` is :func:`receiver.phy.exposure.overlap_matrix` (exact overlap of row ``i``'s
window with chip ``k``, at sub-row timing).  A row's window touches at most
``K`` consecutive bits; the trellis state is the last ``K - 1`` bits (2**(K-1)
states: 2, 4, 8, 16, 32 for ESR 1.7, 3.3, 4.7, 6.7, 10), every row is charged to
the bit in which its window ends, and the branch metrics of all rows are built
in one vectorised step.  The recursion itself is a loop over bits with numpy
over states.  Soft output comes from max-log BCJR (forward/backward over the
same branch metrics); its hard decisions are the Viterbi path.

Steps of :meth:`MlseEqualizer.detect`:

1. column combining, weighted by each column's gain / noise variance (rank-1
   fit across columns; residuals give the per-column noise);
2. gain/offset from moments (mean and excess variance against the exposure
   model's own variance for random Manchester data), then refined by least
   squares against the decided sequence;
3. chip timing phase: a grid over one bit period (two chips, which also resolves
   the Manchester bit-phase ambiguity) scored by the Viterbi path metric, then
   decision-directed least squares with parabolic refinement to sub-row
   precision;
4. Viterbi/BCJR at the refined timing -> bits, bit LLRs, per-row chip levels.

All times inside this module are in rows (units of ``Ts``) relative to the start
of the exposure window of ``pixels[0]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, overload

import numpy as np

from receiver.phy import exposure as expo
from receiver.phy import manchester
from receiver.equalizers.base import Equalized
from receiver.frontend.columns import combine_columns
from receiver.types import RoiSignal

__all__ = [
    "Channel",
    "MlseConfig",
    "MlseResult",
    "MlseEqualizer",
    "Trellis",
    "build_trellis",
    "branch_metrics",
    "censored_metrics",
    "viterbi",
    "viterbi_metrics",
    "max_log_bcjr",
    "model_rows",
]

_TINY = 1e-12


# --------------------------------------------------------------------------------------
# data types
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Channel:
    """Everything the detector needs to know about one ROI, in rows.

    ``chip_start`` is the time (rows, relative to the start of the exposure
    window of ``pixels[0]``) at which some *bit's first chip* begins; any value
    congruent modulo two chip periods describes the same timing.  ``gain`` and
    ``offset`` map the exposure-integrated 0/1 chip waveform to the combined
    column signal; ``None`` means "estimate it".
    """

    exposure_rows: float
    chip_period_rows: float
    chip_start: float | None = None
    gain: float | None = None
    offset: float | None = None
    noise_std: float | None = None  # of the combined (per-row) signal

    @property
    def esr(self) -> float:
        return self.exposure_rows / self.chip_period_rows


@dataclass(frozen=True)
class MlseConfig:
    n_phase: int = 8  # coarse timing candidates over one bit period (2 chips)
    refine_timing: bool = True  # decision-directed sub-row refinement of the phase
    iterations: int = 2  # gain/offset (and timing) re-estimation passes after the first decision
    search_rows: int = 2048  # the timing search looks at most at this many rows (phase is global)
    max_memory_bits: int = 9  # refuse channels whose window spans more bits (2**8 states)
    llr_clip: float = 40.0
    lit_rows_only: bool = True  # detect from the ROI's lit rows only (RoiSignal.lit), not its dark margins


@dataclass
class MlseResult:
    """Output of :meth:`MlseEqualizer.detect`.

    Bits are numbered from the first bit any row sees; bit ``j`` starts at row
    ``chip_start + 2 * j * chip_period_rows`` (relative to the start of the
    exposure window of ROI row 0).  LLRs are natural-log ratios
    ``log P(bit=1) / P(bit=0)`` (positive means 1), scaled with the estimated
    noise; chip LLRs are ``log P(chip=1) / P(chip=0)``.
    """

    chip_levels: np.ndarray  # (rows,) P(chip at the start of row i's window is 1)
    row_reliability: np.ndarray  # (rows,) |2p - 1|
    bits: np.ndarray  # (n_bits,) uint8, the Viterbi path
    bit_llr: np.ndarray  # (n_bits,)
    chip_llr: np.ndarray  # (2 n_bits,)
    chip_start: float  # rows, start of bit 0, in (-2P, 0]
    chip_period_rows: float
    exposure_rows: float
    gain: float
    offset: float
    noise_std: float  # per-row noise of the combined signal
    path_metric: float  # sum of squared residuals of the Viterbi path
    signal: np.ndarray  # (rows,) combined column signal the detector saw
    valid: np.ndarray  # (rows,) bool
    memory_bits: int  # K: bits a window can touch; 2**(K-1) states
    warnings: list[str] = field(default_factory=list)

    @property
    def chips(self) -> np.ndarray:
        return manchester.encode(self.bits)

    @property
    def bit_start_rows(self) -> np.ndarray:
        return self.chip_start + 2.0 * self.chip_period_rows * np.arange(self.bits.size)

    @property
    def channel(self) -> Channel:
        return Channel(self.exposure_rows, self.chip_period_rows, self.chip_start, self.gain, self.offset, self.noise_std)

    def model(self) -> np.ndarray:
        """The noiseless signal the decided sequence predicts for each row."""
        return model_rows(self.chips, self.chip_start, self.chip_period_rows, self.exposure_rows,
                          self.signal.size, self.gain, self.offset)


# --------------------------------------------------------------------------------------
# column combining
# --------------------------------------------------------------------------------------
# --------------------------------------------------------------------------------------
# the trellis: which rows charge which bit, and their exact overlap weights
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trellis:
    memory_bits: int  # K
    n_bits: int
    row_bit: np.ndarray  # (rows,) bit in which each row's window ends
    local_w: np.ndarray  # (rows, 2K) overlap of each row with the chips of bits row_bit-K+1 .. row_bit
    bit_slices: np.ndarray  # (n_bits + 1,) rows [bit_slices[j], bit_slices[j+1]) charge bit j
    hyp_chips: np.ndarray  # (2K, 2**K) chips of every branch hypothesis

    @property
    def n_states(self) -> int:
        return 1 << (self.memory_bits - 1)

    def square_sums(self, valid: np.ndarray | None = None) -> np.ndarray:
        """(n_bits, 2**K): per bit, the sum over its valid rows of each hypothesis's squared noiseless
        level.  Kept for the last valid-row mask (the lit rows rarely change between frames)."""
        key = None if valid is None or valid.all() else valid.tobytes()
        kept = self.__dict__.get("_square_sums")
        if kept is not None and kept[0] == key:
            return kept[1]
        sq = np.square(self.local_w @ self.hyp_chips)  # (rows, 2**K)
        if valid is not None and key is not None:
            sq[~valid] = 0.0
        out = _bit_sums(sq, self.bit_slices)
        object.__setattr__(self, "_square_sums", (key, out))
        return out


def _hypothesis_chips(k: int) -> np.ndarray:
    """Chips (2K, 2**K) of branch ``h``: bit ``m`` (oldest first) is ``(h >> (K-1-m)) & 1``."""
    h = np.arange(1 << k)
    bits = (h[None, :] >> (k - 1 - np.arange(k))[:, None]) & 1  # (K, 2**K)
    return np.ascontiguousarray(manchester.encode(bits.T).reshape(1 << k, 2 * k).T, dtype=np.float64)


def build_trellis(n_rows: int, exposure_rows: float, chip_period_rows: float, chip_start: float,
                  max_memory_bits: int = 9) -> Trellis:
    """Row-to-bit bookkeeping and overlap weights for bit 0 starting at ``chip_start`` (<= 0)."""
    e, p, c0 = float(exposure_rows), float(chip_period_rows), float(chip_start)
    if not (e > 0 and p > 0 and math.isfinite(e) and math.isfinite(p) and math.isfinite(c0)):
        raise ValueError(f"bad channel timing: exposure {e} rows, chip period {p} rows, chip start {c0}")
    if c0 > 1e-9:
        raise ValueError(f"chip_start must be <= 0 (bit 0 must begin at or before row 0), got {c0}")
    t = np.arange(n_rows, dtype=np.float64)
    bitlen = 2.0 * p
    first = np.floor((t - c0) / bitlen + 1e-9).astype(np.int64)
    last = np.ceil((t + e - c0) / bitlen - 1e-9).astype(np.int64) - 1
    last = np.maximum(last, first)
    k = int((last - first).max()) + 1 if n_rows else 1
    if k > max_memory_bits:
        raise ValueError(
            f"an exposure of {e:.2f} rows spans {k} bits of {bitlen:.2f} rows (ESR {e / p:.1f}): "
            f"more than the {max_memory_bits} the detector is configured for"
        )
    n_bits = int(last.max()) + 1 if n_rows else 0
    base = last - (k - 1)  # oldest bit of each row's hypothesis
    rel = t - (c0 + bitlen * base)  # row start relative to the first chip of that oldest bit
    local_w = expo.overlap_matrix(rel, e, 0.0, p, 2 * k)
    slices = np.searchsorted(last, np.arange(n_bits + 1), side="left")
    return Trellis(k, n_bits, last, local_w, slices, _hypothesis_chips(k))


def _bit_sums(x: np.ndarray, slices: np.ndarray) -> np.ndarray:
    """Sums of ``x``'s rows (rows[, m]) over each bit's rows ``[slices[j], slices[j + 1])``."""
    cs = np.concatenate([np.zeros((1,) + x.shape[1:]), np.cumsum(x, axis=0)])
    return cs[slices[1:]] - cs[slices[:-1]]


def branch_metrics(y: np.ndarray, tr: Trellis, gain: float, offset: float,
                   valid: np.ndarray | None = None) -> np.ndarray:
    """Sum of squared residuals of each bit's rows under each of the 2**K hypotheses (n_bits, 2**K).

    With ``d = y - offset`` and ``m_h`` a row's noiseless level under hypothesis ``h``, a bit's
    metric is ``sum d^2 - 2 gain sum d m_h + gain^2 sum m_h^2`` over its valid rows.  The middle
    sum is ``(sum d w) @ chips_h`` with ``w`` the row's 2K chip overlaps, so no (rows x 2**K) array
    is made per call; the last one belongs to the trellis and the valid rows, and is kept
    (:meth:`Trellis.square_sums`).  In float64 this is the direct sum to about 1e-12 relative.
    """
    d = np.asarray(y, dtype=np.float64) - offset
    if valid is not None:
        valid = np.asarray(valid, dtype=bool)
        d = np.where(valid, d, 0.0)
    a = _bit_sums(d * d, tr.bit_slices)  # (n_bits,)
    b = _bit_sums(d[:, None] * tr.local_w, tr.bit_slices) @ tr.hyp_chips  # (n_bits, 2**K)
    bm = a[:, None] - (2.0 * gain) * b + (gain * gain) * tr.square_sums(valid)
    return np.maximum(bm, 0.0, out=bm)  # a sum of squares; rounding may leave -1e-15


def censored_metrics(y: np.ndarray, tr: Trellis, gain: float, offset: float, clipped: np.ndarray) -> np.ndarray:
    """(n_bits, 2**K): per bit, over its ``clipped`` rows, ``max(0, y - level_h)^2`` summed.

    A row at the sensor's full scale says only that its light was at least what it reads: a hypothesis
    is charged where it predicts less than that, and not where it predicts more (the ML metric of a
    clipped Gaussian observation at high SNR).  Where every hypothesis of a bit predicts at least the
    clip, the bit's metric does not depend on it and its LLR is 0: nothing is decided from clipping alone.
    """
    out = np.zeros((tr.n_bits, tr.hyp_chips.shape[1]))
    rows = np.flatnonzero(clipped)
    if rows.size == 0 or tr.n_bits == 0:
        return out
    pred = offset + gain * (tr.local_w[rows] @ tr.hyp_chips)  # (clipped rows, 2**K) noiseless levels
    short = np.maximum(np.asarray(y, dtype=np.float64)[rows, None] - pred, 0.0)
    np.add.at(out, tr.row_bit[rows], short * short)
    return out


def _metrics(y: np.ndarray, tr: Trellis, gain: float, offset: float, valid: np.ndarray | None,
             clipped: np.ndarray | None) -> np.ndarray:
    """:func:`branch_metrics` over the ``valid`` rows, plus :func:`censored_metrics` over the ``clipped`` ones."""
    bm = branch_metrics(y, tr, gain, offset, valid)
    if clipped is not None:
        bm += censored_metrics(y, tr, gain, offset, clipped)
    return bm


# --------------------------------------------------------------------------------------
# Viterbi and max-log BCJR over bits
# --------------------------------------------------------------------------------------
# Branch h (K bits, oldest = MSB, newest = LSB) leaves state h >> 1 and enters state h & (S-1).
@overload
def viterbi(bm: np.ndarray, traceback: Literal[True] = True) -> tuple[np.ndarray, float]: ...
@overload
def viterbi(bm: np.ndarray, traceback: bool) -> tuple[np.ndarray | None, float]: ...
def viterbi(bm: np.ndarray, traceback: bool = True) -> tuple[np.ndarray | None, float]:
    """Minimum-metric bit sequence through branch metrics ``bm`` (n_bits, 2S).

    All start states are free (bits before the first row are unobserved).
    Returns (bits or None, path metric).
    """
    n, two_s = bm.shape
    s = two_s // 2
    if n == 0:
        return np.zeros(0, dtype=np.uint8), 0.0
    metric = np.zeros(s)
    prev = np.arange(two_s) >> 1
    dec = np.empty((n, s), dtype=np.bool_) if traceback else None
    for j in range(n):
        cand = (metric[prev] + bm[j]).reshape(2, s)  # row 0: dropped bit 0, row 1: dropped bit 1
        if dec is not None:
            d = cand[1] < cand[0]
            dec[j] = d
            metric = np.where(d, cand[1], cand[0])
        else:
            metric = cand.min(axis=0)
    best = int(np.argmin(metric))
    total = float(metric[best])
    if dec is None:
        return None, total
    bits = np.empty(n, dtype=np.uint8)
    st = best
    for j in range(n - 1, -1, -1):
        h = st + s * int(dec[j, st])
        bits[j] = h & 1
        st = h >> 1
    return bits, total


def viterbi_metrics(bms: list[np.ndarray]) -> np.ndarray:
    """The minimum path metric of each of several branch-metric arrays of one width (2S), at once.

    The same recursion as ``viterbi(bm, traceback=False)`` for every array, run as one loop over
    bits with numpy over (arrays, states), so its Python overhead is paid once (the detector's
    timing search scores 8 phase candidates this way).  A shorter array is padded with zero-metric
    bits at its end; that leaves its minimum unchanged, because every state is a predecessor of
    some state, so the values are those of separate calls.
    """
    if not bms:
        return np.zeros(0)
    two_s = bms[0].shape[1]
    if any(b.ndim != 2 or b.shape[1] != two_s for b in bms):
        raise ValueError("viterbi_metrics: every branch-metric array must be (n_bits, 2S) with one 2S")
    n = max(b.shape[0] for b in bms)
    s = two_s // 2
    stack = np.zeros((len(bms), n, two_s))
    for i, b in enumerate(bms):
        stack[i, : b.shape[0]] = b
    prev = np.arange(two_s) >> 1
    metric = np.zeros((len(bms), s))
    for j in range(n):
        metric = (metric[:, prev] + stack[:, j]).reshape(len(bms), 2, s).min(axis=1)
    return metric.min(axis=1)


def _bcjr_minima(bm: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Max-log BCJR's forward/backward pass: per bit, the smallest total metric of a path through a
    0 and through a 1, and the minimum path metric (the sum of the forward renormalisations).
    No bits: empty arrays and 0."""
    n, two_s = bm.shape
    s = two_s // 2
    h = np.arange(two_s)
    prev, nxt = h >> 1, h & (s - 1)
    alpha = np.empty((n + 1, s))
    beta = np.empty((n + 1, s))
    alpha[0] = 0.0
    beta[n] = 0.0
    shift = 0.0
    for j in range(n):
        a = (alpha[j][prev] + bm[j]).reshape(2, s).min(axis=0)
        amin = a.min()
        shift += amin
        alpha[j + 1] = a - amin
    for j in range(n - 1, -1, -1):
        b = (bm[j] + beta[j + 1][nxt]).reshape(s, 2).min(axis=1)
        beta[j] = b - b.min()
    tot = alpha[:-1][:, prev] + bm + beta[1:][:, nxt]  # (n, 2S)
    return tot[:, 0::2].min(axis=1), tot[:, 1::2].min(axis=1), float(shift)


def max_log_bcjr(bm: np.ndarray, noise_var: float, llr_clip: float = 40.0) -> tuple[np.ndarray, np.ndarray, float]:
    """Max-log BCJR: per-bit LLRs (positive = 1), hard bits (= the Viterbi path) and the path metric.

    ``bm`` are sums of squared residuals; the log-likelihood of a branch is
    ``-bm / (2 noise_var)``.
    """
    m0, m1, metric = _bcjr_minima(bm)
    return _llr(m0, m1, noise_var, llr_clip), (m1 < m0).astype(np.uint8), metric


def _llr(m0: np.ndarray, m1: np.ndarray, noise_var: float, llr_clip: float) -> np.ndarray:
    return np.clip((m0 - m1) / (2.0 * max(noise_var, _TINY)), -llr_clip, llr_clip)


# --------------------------------------------------------------------------------------
# the exposure model applied to a decided sequence
# --------------------------------------------------------------------------------------
def model_rows(chips: np.ndarray, chip_start: float, chip_period_rows: float, exposure_rows: float,
               n_rows: int, gain: float = 1.0, offset: float = 0.0) -> np.ndarray:
    r = expo.integrate_rows(np.asarray(chips, dtype=np.float64), chip_start, chip_period_rows,
                            np.arange(n_rows, dtype=np.float64), exposure_rows)
    return gain * r + offset


def _fit_affine(y: np.ndarray, r: np.ndarray, valid: np.ndarray) -> tuple[float, float, float]:
    """Least-squares ``y = g r + o`` on valid rows; returns (g, o, residual sum of squares)."""
    yv, rv = y[valid], r[valid]
    rm, ym = rv.mean(), yv.mean()
    var = float(((rv - rm) ** 2).sum())
    if var <= _TINY:
        return float("nan"), float(ym), float("inf")
    g = float(((rv - rm) * (yv - ym)).sum() / var)
    o = float(ym - g * rm)
    res = float(((yv - g * rv - o) ** 2).sum())
    return g, o, res


_VAR_CACHE: dict[tuple[float, float], float] = {}


def _model_variance(exposure_rows: float, chip_period_rows: float) -> float:
    """Variance over rows of the exposure-integrated waveform of random Manchester data."""
    key = (round(exposure_rows, 3), round(chip_period_rows, 3))
    if key not in _VAR_CACHE:
        rng = np.random.default_rng(12345)
        bits = rng.integers(0, 2, 4000)
        chips = manchester.encode(bits).astype(np.float64)
        n = int((chips.size * chip_period_rows - exposure_rows) // 1) - 2
        n = max(n, 16)
        t = np.arange(n) + rng.uniform(0, 2 * chip_period_rows)
        r = expo.integrate_rows(chips, 0.0, chip_period_rows, t, exposure_rows)
        _VAR_CACHE[key] = float(r.var())
    return _VAR_CACHE[key]


def _wrap_start(c0: float, bitlen: float) -> float:
    """Bring a bit start into (-bitlen, 0]."""
    return c0 - bitlen * math.ceil(c0 / bitlen - 1e-9)


# --------------------------------------------------------------------------------------
# the detector
# --------------------------------------------------------------------------------------
class MlseEqualizer:
    """Viterbi (MLSE) detector behind the :class:`~receiver.equalizers.base.Equalizer` interface.

    Args:
        config: detector options.
        channel: optional fixed channel (any ``None`` field is estimated). Give
            every field, e.g. from a simulator's truth, to get the known-channel
            bound; give only ``exposure_rows``/``chip_period_rows`` to override
            the RoiSignal's link.
        calibrator: optional :class:`receiver.equalizers.calibration.ExposureCalibrator`;
            when given, every ROI first updates it and is detected with its
            current estimates.
    """

    name = "mlse"

    def __init__(self, config: MlseConfig | None = None, channel: Channel | None = None, calibrator=None):
        self.config = config or MlseConfig()
        self.channel = channel
        self.calibrator = calibrator
        self._trellises: dict[tuple, Trellis] = {}  # the timing search's candidates, per link and ROI height

    # -- public -------------------------------------------------------------
    def equalize(self, roi: RoiSignal) -> Equalized:
        res = self.detect(roi)
        return Equalized(
            values=res.chip_levels.astype(np.float32),
            valid=res.valid.copy(),
            warnings=list(res.warnings),
        )

    def detect(self, roi: RoiSignal, channel: Channel | None = None) -> MlseResult:
        """Detect the bits of one ROI; ``channel`` (or the constructor's) fixes what it gives."""
        ch = channel or self.channel
        if self.calibrator is not None and ch is None:
            est = self.calibrator.update(roi)
            # the calibrator measured this frame's phase too (unless it skipped the frame)
            phase = est.phase if est.frame_exposure_us is not None else None
            ch = Channel(est.exposure_rows, est.chip_period_rows, chip_start=phase)
        if ch is None:
            link = roi.link
            ch = Channel(link.exposure_rows, link.rows_per_chip)
        pixels = np.asarray(roi.pixels, dtype=np.float64)
        valid = np.asarray(roi.valid, dtype=bool) & np.all(np.isfinite(pixels), axis=1)
        pixels = np.where(np.isfinite(pixels), pixels, 0.0)
        clipped = None if roi.clipped is None else np.asarray(roi.clipped, dtype=bool)
        y, _ = combine_columns(pixels, valid if clipped is None else valid & ~clipped)
        if roi.lit is None or not self.config.lit_rows_only:
            return self.detect_signal(y, ch, valid, clipped)
        # Only the rows the source lights are evidence: the dark rows the preprocessor keeps around
        # the source (two chips either side) are not an exposure of Manchester chips, and fitting
        # them biased the gain and pulled the path, so that the last bits before the source's
        # bottom edge came out wrong (a packet lost, or published late with wrong data: issue 12).
        # Their chip levels still come out (from the bits the lit rows' windows see), marked valid.
        lit = np.zeros(roi.rows, dtype=bool)
        lit[max(0, roi.lit[0]) : max(0, roi.lit[1])] = True
        res = self.detect_signal(y, ch, valid & lit, clipped)
        if res.bits.size:
            res.valid = valid & np.isfinite(y)
        return res

    def detect_signal(self, y: np.ndarray, channel: Channel, valid: np.ndarray | None = None,
                      clipped: np.ndarray | None = None) -> MlseResult:
        """Detect from an already combined row signal ``y`` (rows,); ``clipped``: rows at the sensor's full
        scale, whose reading is only a lower bound on their light (:func:`censored_metrics`).  The gain, offset
        and timing are measured on the other rows."""
        cfg = self.config
        y = np.asarray(y, dtype=np.float64)
        n = y.size
        v = np.ones(n, dtype=bool) if valid is None else np.asarray(valid, dtype=bool).copy()
        v &= np.isfinite(y)
        y = np.where(np.isfinite(y), y, 0.0)
        warnings: list[str] = []
        e, p = float(channel.exposure_rows), float(channel.chip_period_rows)
        bitlen = 2 * p
        if v.sum() < max(8, int(2 * bitlen)):
            return self._empty(y, v, channel, ["mlse: too few valid rows to detect anything"])
        seen = v  # every valid row, clipped or not
        cens = None
        if clipped is not None and (clipped & v).any():
            cens = clipped & v
            v = v & ~cens  # the rows read as they are
            if v.sum() < max(8, int(4 * bitlen), int(0.05 * seen.sum())):  # gain and timing from too few rows
                return self._empty(y, seen, channel, [
                    f"mlse: the source clips in {100 * cens.sum() / max(seen.sum(), 1):.0f} % of its rows: "
                    "too few unclipped rows to detect anything"])

        g, o = channel.gain, channel.offset
        if g is None or o is None:
            # from every row, the clipped ones at their reading: the unclipped alone are the dim ones, whose spread
            # understates the swing (a first guess; the fit against the decided chips below uses the unclipped)
            g0, o0 = self._moment_affine(y, seen, e, p, channel.noise_std)
            g = g0 if g is None else g
            o = o0 if o is None else o

        # -- timing ---------------------------------------------------------
        if channel.chip_start is None:
            m = min(n, max(cfg.search_rows, int(8 * bitlen + e)))
            ys, vs = y[:m], v[:m]
            cs = None if cens is None else cens[:m]
            c0 = self._coarse_phase(ys, vs, e, p, g, o, cs)
            for _ in range(max(cfg.iterations, 1)):
                tr = build_trellis(m, e, p, c0, cfg.max_memory_bits)
                # the clipped rows tell the bit phase apart (Manchester's one-chip ambiguity)
                bits, _ = viterbi(_metrics(ys, tr, g, o, vs, cs))
                chips = manchester.encode(bits)
                if cfg.refine_timing:
                    c0 = self._refine_phase(ys, vs, chips, c0, e, p, bitlen / cfg.n_phase / 2)
                if channel.gain is None or channel.offset is None:
                    gf, of, _ = _fit_affine(ys, model_rows(chips, c0, p, e, m), vs)
                    if math.isfinite(gf) and gf > 0:
                        g = gf if channel.gain is None else g
                        o = of if channel.offset is None else o
                c0 = _wrap_start(c0, bitlen)
        else:
            c0 = _wrap_start(float(channel.chip_start), bitlen)

        # -- final detection over the whole ROI --------------------------------
        tr = build_trellis(n, e, p, c0, cfg.max_memory_bits)
        bm = branch_metrics(y, tr, g, o, v)
        if (channel.gain is None or channel.offset is None) and (n > cfg.search_rows or channel.chip_start is not None):
            bits, _ = viterbi(bm)
            gf, of, _ = _fit_affine(y, model_rows(manchester.encode(bits), c0, p, e, n), v)
            if math.isfinite(gf) and gf > 0:
                g = gf if channel.gain is None else g
                o = of if channel.offset is None else o
                bm = branch_metrics(y, tr, g, o, v)
        if cens is not None:
            bm += censored_metrics(y, tr, g, o, cens)
        # the noise variance comes from the minimum path metric, which BCJR's forward pass gives too
        # (a separate Viterbi pass for it cost a tenth of the detector)
        m0, m1, metric = _bcjr_minima(bm)
        bits = (m1 < m0).astype(np.uint8)
        if channel.noise_std is not None:
            noise_var = float(channel.noise_std) ** 2
        else:
            noise_var = max(metric / max(int(v.sum()) - 3, 1), (1e-6 * abs(g)) ** 2, _TINY)
        llr = _llr(m0, m1, noise_var, cfg.llr_clip)
        if g <= 0 or not math.isfinite(g):
            warnings.append("mlse: no usable signal swing (gain <= 0)")
        return self._result(y, seen, bits, llr, c0, p, e, g, o, math.sqrt(noise_var), metric, tr.memory_bits, warnings)

    # -- steps ------------------------------------------------------------------
    @staticmethod
    def _moment_affine(y, v, e, p, noise_std) -> tuple[float, float]:
        yv = y[v]
        if noise_std is None:
            d2 = np.diff(yv, 2)
            # the second difference of a smooth exposure-integrated signal is mostly noise (var 6 s^2);
            # the median absolute value keeps chip transitions from inflating it
            noise_var = (np.median(np.abs(d2)) / 0.6745) ** 2 / 6.0 if d2.size else 0.0
        else:
            noise_var = float(noise_std) ** 2
        var_r = _model_variance(e, p)
        excess = max(float(yv.var()) - noise_var, 0.05 * float(yv.var()), _TINY)
        g = math.sqrt(excess / max(var_r, _TINY))
        o = float(yv.mean()) - 0.5 * g
        return g, o

    def _coarse_trellis(self, n_rows: int, e: float, p: float, c: float) -> Trellis:
        """The trellis of one timing candidate: the same for every frame of a link, so kept."""
        key = (n_rows, e, p, c, self.config.max_memory_bits)
        cache = self._trellises
        tr = cache.get(key)
        if tr is None:
            if len(cache) >= 4 * max(self.config.n_phase, 1):  # another link or ROI height: start again
                cache.clear()
            tr = cache[key] = build_trellis(n_rows, e, p, c, self.config.max_memory_bits)
        return tr

    def _coarse_phase(self, y, v, e, p, g, o, cens=None) -> float:
        """The candidate (of ``n_phase`` over one bit) with the smallest Viterbi path metric; the
        first one on a tie, and the first when none is finite."""
        bitlen = 2 * p
        n = self.config.n_phase
        cands = -bitlen * (np.arange(n) + 0.5) / n
        trellises = [self._coarse_trellis(y.size, e, p, float(c)) for c in cands]
        metrics = np.full(n, np.inf)
        widths: dict[int, list[int]] = {}
        for i, tr in enumerate(trellises):  # candidates whose windows span another number of bits
            widths.setdefault(tr.memory_bits, []).append(i)
        for idx in widths.values():
            metrics[idx] = viterbi_metrics([_metrics(y, trellises[i], g, o, v, cens) for i in idx])
        metrics[~np.isfinite(metrics)] = np.inf
        return float(cands[int(np.argmin(metrics))])

    @staticmethod
    def _refine_phase(y, v, chips, c0, e, p, half_span) -> float:
        """Decision-directed least squares over the phase, two rounds of grid + parabola."""
        n = y.size
        t = np.arange(n, dtype=np.float64)
        bitlen = 2 * p
        # rows whose windows lie inside the decided bits for any candidate shift
        inner = v & (t >= c0 + bitlen + 2 * half_span) & (t + e <= c0 + bitlen * (chips.size // 2 - 1) - 2 * half_span)
        if inner.sum() < 8:
            return c0
        yi = y[inner]
        ti = t[inner]
        lv = chips.astype(np.float64)
        center = c0
        span = half_span
        for _ in range(2):
            offs = np.linspace(-span, span, 9)
            starts = ti[None, :] - (center + offs)[:, None]
            r = expo.integrate_rows(lv, 0.0, p, starts, e)  # one waveform, (9, rows) row starts
            rm = r.mean(axis=1, keepdims=True)
            rc = r - rm
            yc = yi - yi.mean()
            gg = (rc @ yc) / np.maximum((rc * rc).sum(axis=1), _TINY)
            sse = ((yc[None, :] - gg[:, None] * rc) ** 2).sum(axis=1)
            k = int(np.argmin(sse))
            if 0 < k < offs.size - 1:
                a, b, c = sse[k - 1], sse[k], sse[k + 1]
                den = a - 2 * b + c
                step = offs[1] - offs[0]
                delta = 0.5 * (a - c) / den * step if den > _TINY else 0.0
                center = center + offs[k] + float(np.clip(delta, -step, step))
            else:
                center = center + offs[k]
            span = span / 4
        return center

    # -- output -------------------------------------------------------------------
    def _result(self, y, v, bits, llr, c0, p, e, g, o, noise_std, metric, k, warnings) -> MlseResult:
        chip_llr = np.empty(2 * bits.size)
        chip_llr[0::2] = -llr
        chip_llr[1::2] = llr
        t = np.arange(y.size, dtype=np.float64)
        idx = np.clip(np.floor((t - c0) / p + 1e-9).astype(np.int64), 0, max(chip_llr.size - 1, 0))
        lv = chip_llr[idx] if chip_llr.size else np.zeros(y.size)
        prob = 1.0 / (1.0 + np.exp(-lv))
        return MlseResult(
            chip_levels=prob,
            row_reliability=np.abs(2 * prob - 1),
            bits=bits,
            bit_llr=llr,
            chip_llr=chip_llr,
            chip_start=float(c0),
            chip_period_rows=float(p),
            exposure_rows=float(e),
            gain=float(g),
            offset=float(o),
            noise_std=float(noise_std),
            path_metric=float(metric),
            signal=y,
            valid=v,
            memory_bits=int(k),
            warnings=warnings,
        )

    def _empty(self, y, v, channel, warnings) -> MlseResult:
        z = np.zeros(0)
        return MlseResult(
            chip_levels=np.full(y.size, 0.5), row_reliability=np.zeros(y.size), bits=np.zeros(0, dtype=np.uint8),
            bit_llr=z, chip_llr=z, chip_start=0.0, chip_period_rows=float(channel.chip_period_rows),
            exposure_rows=float(channel.exposure_rows), gain=float("nan"), offset=float("nan"),
            noise_std=float("nan"), path_metric=float("nan"), signal=y, valid=np.zeros(y.size, dtype=bool),
            memory_bits=0, warnings=warnings,
        )
