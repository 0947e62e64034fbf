"""Resampling the ROI's rows to a fixed number of rows per chip, and back.

The row period only sets how many rows one chip spans (``Npps = t_sym / Ts``, 3-8 for the
common Pi and UVC cameras at the default 94.5 us chip).  The scene-general CAE
(``receiver.equalizers.general``) works on a canonical grid of ``K`` rows per chip (5 by
default): the ROI is resampled along its rows (every column alike) to the canonical period
``Tc = t_sym / K``, the network runs there, and its chip levels are mapped back onto the ROI's
own rows, so the equalizer's output keeps its contract (one chip level per ROI row).

Times are measured in source rows: canonical sample ``j`` lies at source row ``p_j = start +
j * ratio`` with ``ratio = Tc / Ts = Npps / K``.  Where the canonical grid is sparser than
the rows (``ratio > 1``) every canonical sample is the mean over a box of ``ratio`` source rows
around ``p_j`` (each row taken as constant over ``[i - 1/2, i + 1/2)``), which keeps the noise
averaging of the many rows; where it is denser (``ratio <= 1``) it is the linear
interpolation between the two nearest rows.  Either way a resampling is a short list of taps
(source row indices and weights) per output sample, built by :func:`taps` and applied by
:func:`apply`; the training generator (``trainer.general``) calls the same two functions, so
training sees the receiver's resampling artefacts.
"""

from __future__ import annotations

import math

import numpy as np

CANONICAL_ROWS_PER_CHIP = 5.0


class ResampleError(ValueError):
    """A resampling the signal cannot support (no rows, a non-positive or non-finite ratio)."""


def ratio_for(rows_per_chip: float, canonical: float = CANONICAL_ROWS_PER_CHIP) -> float:
    """Source rows per canonical sample: ``Npps / K``."""
    if not (math.isfinite(rows_per_chip) and rows_per_chip > 0):
        raise ResampleError(f"rows per chip must be a positive number, got {rows_per_chip!r}")
    return float(rows_per_chip) / float(canonical)


def canonical_length(n_rows: int, ratio: float) -> int:
    """How many canonical samples cover source rows ``0 .. n_rows - 1`` (the first at row 0)."""
    if n_rows < 1:
        raise ResampleError("cannot resample an empty ROI")
    if not (math.isfinite(ratio) and ratio > 0):
        raise ResampleError(f"resampling ratio must be a positive number, got {ratio!r}")
    return int(math.floor((n_rows - 1) / ratio + 1e-9)) + 1


def taps(n_in: int, positions: np.ndarray, ratio) -> tuple[np.ndarray, np.ndarray]:
    """Source row indices and weights (each (..., n_out, k)) giving the samples at ``positions``.

    ``positions`` (..., n_out): fractional source rows; ``ratio`` (scalar or broadcastable to
    ``positions[..., :1]``): source rows per output sample, which selects a box mean
    (``ratio > 1``) or linear interpolation (``ratio <= 1``) per output sample.  Positions
    outside ``[0, n_in - 1]`` take the nearest row's value.  Weights sum to 1 for every sample.
    """
    if n_in < 1:
        raise ResampleError("cannot resample an empty ROI")
    p = np.clip(np.asarray(positions, dtype=np.float64), 0.0, n_in - 1.0)
    r = np.broadcast_to(np.asarray(ratio, dtype=np.float64), p.shape[:-1] + (1,))
    if not np.all(np.isfinite(r) & (r > 0)):
        raise ResampleError("resampling ratio must be a positive number")
    rmax = float(r.max())
    if n_in == 1:
        return np.zeros(p.shape + (1,), np.int64), np.ones(p.shape + (1,), np.float64)
    if rmax <= 1.0:  # linear interpolation only: two taps
        i0 = np.clip(np.floor(p), 0, n_in - 2).astype(np.int64)
        w1 = p - i0
        return np.stack([i0, i0 + 1], axis=-1), np.stack([1.0 - w1, w1], axis=-1)
    # box means (and linear interpolation where r <= 1): k taps cover the widest box
    k = int(math.ceil(rmax)) + 2
    half = np.maximum(r, 1.0) / 2.0
    a = np.clip(p - half, -0.5, n_in - 0.5)
    b = np.clip(p + half, -0.5, n_in - 0.5)
    first = np.floor(a + 0.5).astype(np.int64)
    idx = first[..., None] + np.arange(k)
    overlap = np.clip(np.minimum(b[..., None], idx + 0.5) - np.maximum(a[..., None], idx - 0.5), 0.0, None)
    w = overlap / np.maximum(b - a, 1e-12)[..., None]
    lin = np.broadcast_to(r <= 1.0, p.shape)
    if lin.any():  # samples that interpolate: two taps, the rest zero
        i0 = np.clip(np.floor(p), 0, n_in - 2).astype(np.int64)
        w1 = p - i0
        idx = np.where(lin[..., None], i0[..., None] + np.arange(k), idx)
        wl = np.zeros_like(w)
        wl[..., 0] = 1.0 - w1
        wl[..., 1] = w1
        w = np.where(lin[..., None], wl, w)
    inside = (idx >= 0) & (idx < n_in)
    w = np.where(inside, w, 0.0)
    return np.clip(idx, 0, n_in - 1), w


def apply(x: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Resample ``x`` along its rows with taps from :func:`taps`.

    ``x``: (rows,) or (rows, M) with ``idx``/``w`` (n_out, k); or a batch (B, rows[, M]) with
    (B, n_out, k) taps.  Returns float32 (n_out[, M]) or (B, n_out[, M]).
    """
    x = np.asarray(x, dtype=np.float32)
    w = w.astype(np.float32)
    if idx.ndim == 2:  # one signal
        g = np.take(x, idx, axis=0)  # (n_out, k[, M]); x[idx] gives the same, 3x slower
        return np.einsum("ok...,ok->o...", g, w) if g.ndim == 3 else (g * w).sum(axis=-1)
    b = np.arange(x.shape[0])[:, None, None]
    g = x[b, idx]  # (B, n_out, k[, M])
    return np.einsum("bok...,bok->bo...", g, w) if g.ndim == 4 else (g * w).sum(axis=-1)


def to_canonical(x: np.ndarray, rows_per_chip: float, canonical: float = CANONICAL_ROWS_PER_CHIP) -> np.ndarray:
    """The ROI (rows[, M]) on the canonical grid: sample ``j`` at source row ``j * Npps / K``."""
    n = int(np.asarray(x).shape[0])
    ratio = ratio_for(rows_per_chip, canonical)
    m = canonical_length(n, ratio)
    idx, w = taps(n, np.arange(m) * ratio, ratio)
    return apply(x, idx, w)


def from_canonical(y: np.ndarray, n_rows: int, rows_per_chip: float,
                   canonical: float = CANONICAL_ROWS_PER_CHIP) -> np.ndarray:
    """Canonical-grid values (m[, M]) back onto the ``n_rows`` ROI rows, by linear interpolation.

    ROI row ``i`` lies at canonical position ``i / ratio``.  The equalizer's output is a chip
    level sampled at each row's exposure start, so it is interpolated, never box-averaged (a
    box would blur the chip edges the decoder reads between).
    """
    y = np.asarray(y)
    m = int(y.shape[0])
    ratio = ratio_for(rows_per_chip, canonical)
    idx, w = taps(m, np.arange(n_rows) / ratio, 1.0)
    return apply(y, idx, w)


class RowResampler:
    """Both directions for one ROI height and one rows-per-chip, taps built once (ROIs rarely change)."""

    def __init__(self, n_rows: int, rows_per_chip: float, canonical: float = CANONICAL_ROWS_PER_CHIP):
        self.n_rows = int(n_rows)
        self.rows_per_chip = float(rows_per_chip)
        self.ratio = ratio_for(rows_per_chip, canonical)
        self.length = canonical_length(self.n_rows, self.ratio)
        self._fwd = taps(self.n_rows, np.arange(self.length) * self.ratio, self.ratio)
        self._back = taps(self.length, np.arange(self.n_rows) / self.ratio, 1.0)

    @property
    def forward_taps(self) -> tuple[np.ndarray, np.ndarray]:
        """(length, k) ROI rows and weights giving each canonical sample (read-only use)."""
        return self._fwd

    @property
    def back_taps(self) -> tuple[np.ndarray, np.ndarray]:
        """(n_rows, k) canonical samples and weights giving each ROI row's level (read-only use)."""
        return self._back

    def forward(self, x: np.ndarray) -> np.ndarray:
        """(n_rows[, M]) -> (length[, M])."""
        if np.asarray(x).shape[0] != self.n_rows:
            raise ResampleError(f"expected {self.n_rows} rows, got {np.asarray(x).shape[0]}")
        return apply(x, *self._fwd)

    def back(self, y: np.ndarray) -> np.ndarray:
        """(length[, M]) -> (n_rows[, M])."""
        if np.asarray(y).shape[0] != self.length:
            raise ResampleError(f"expected {self.length} canonical samples, got {np.asarray(y).shape[0]}")
        return apply(y, *self._back)

    def back_mask(self, ok: np.ndarray) -> np.ndarray:
        """A canonical-grid validity mask (length,) on the ROI rows: valid where every tap with weight is."""
        return _mask_through(ok, *self._back)

    def forward_mask(self, valid: np.ndarray) -> np.ndarray:
        """An ROI validity mask (n_rows,) on the canonical grid, the same rule."""
        return _mask_through(valid, *self._fwd)


def _mask_through(mask: np.ndarray, idx: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A validity mask resampled with taps ``(idx, w)``: valid where every tap with weight is."""
    mask = np.asarray(mask, bool)
    if mask.all():  # the usual case: every sample valid, so every output is
        return np.ones(idx.shape[0], bool)
    return (mask[idx] | (w <= 0)).all(axis=-1)
