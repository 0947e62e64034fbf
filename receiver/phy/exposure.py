"""The rolling-shutter exposure model (paper Eq. 1-3), written once.

Row ``i`` of a frame integrates the light over ``[t_i, t_i + t_exp)`` and
records its mean.  For a piecewise-constant LED waveform (Manchester chips of
equal length) that mean is computed exactly from the running integral of the
waveform, which is piecewise linear: no time grid, no loop.  The paper's
generator, which upsamples chips to 100 ns ticks and takes a moving average,
is the special case where all times are whole ticks, and gives identical
numbers.

All functions take times in one unit of the caller's choice (microseconds,
ticks or rows).  The training generator, the capture simulator and the MLSE
detector all call these functions.
"""

from __future__ import annotations

import math

import numpy as np


def chip_edges(n_chips: int, chip_start: float, chip_period: float) -> np.ndarray:
    """Times of the ``n_chips + 1`` chip boundaries."""
    return chip_start + chip_period * np.arange(n_chips + 1, dtype=np.float64)


def running_integral(levels: np.ndarray, edges: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Integral from ``edges[0]`` to each of ``times`` of the piecewise-constant waveform.

    The waveform is ``levels[k]`` on ``[edges[k], edges[k+1])`` and 0 outside.
    ``levels`` may carry leading batch axes (..., n); ``edges`` is (n + 1,).
    """
    lv = np.asarray(levels, dtype=np.float64)
    widths = np.diff(edges)
    cum = np.concatenate(
        [np.zeros(lv.shape[:-1] + (1,)), np.cumsum(lv * widths, axis=-1)], axis=-1
    )
    t = np.clip(np.asarray(times, dtype=np.float64), edges[0], edges[-1])
    k = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(edges) - 2)
    if lv.ndim == 1:
        return cum[k] + lv[k] * (t - edges[k])
    # batched levels: times broadcast to (..., m), one row of times per waveform
    shape = lv.shape[:-1] + t.shape[-1:]
    t = np.broadcast_to(t, shape)
    k = np.broadcast_to(k, shape)
    return np.take_along_axis(cum, k, axis=-1) + np.take_along_axis(lv, k, axis=-1) * (t - edges[k])


def integrate_rows(
    levels: np.ndarray,
    chip_start: float,
    chip_period: float,
    row_starts: np.ndarray,
    exposure: float,
) -> np.ndarray:
    """Mean of the chip waveform over each row's exposure window.

    Args:
        levels: chip values (..., n_chips), e.g. 0/1 Manchester chips.
        chip_start: time at which chip 0 begins.
        chip_period: length of a chip.
        row_starts: start time of each row's exposure window (n_rows,), or
            (..., n_rows) with one set of rows per waveform of a batch.
        exposure: window length (> 0); or one per waveform of a batch, broadcastable to
            ``row_starts`` (e.g. (batch, 1)).

    Returns:
        array (..., n_rows): the windowed mean; outside the chips the light is 0.
    """
    exp = np.asarray(exposure, dtype=np.float64) if np.ndim(exposure) else float(exposure)
    if not np.all(np.asarray(exp) > 0):
        raise ValueError(f"exposure must be positive, got {exposure}")
    lv = np.asarray(levels, dtype=np.float64)
    edges = chip_edges(lv.shape[-1], chip_start, chip_period)
    rs = np.asarray(row_starts, dtype=np.float64)
    hi = running_integral(lv, edges, rs + exp)
    lo = running_integral(lv, edges, rs)
    return (hi - lo) / exp


def sample_levels(levels: np.ndarray, chip_start: float, chip_period: float, times: np.ndarray) -> np.ndarray:
    """Instantaneous value of the chip waveform at ``times`` (0 outside): the zero-exposure limit."""
    lv = np.asarray(levels, dtype=np.float64)
    k = np.floor((np.asarray(times, dtype=np.float64) - chip_start) / chip_period).astype(np.int64)
    inside = (k >= 0) & (k < lv.shape[-1])
    return np.where(inside, lv[..., np.clip(k, 0, lv.shape[-1] - 1)], 0.0)


def overlap_matrix(
    row_starts: np.ndarray,
    exposure: float,
    chip_start: float,
    chip_period: float,
    n_chips: int,
) -> np.ndarray:
    """``W[i, k]``: fraction of row ``i``'s exposure window covered by chip ``k``.

    ``integrate_rows(levels, ...) == W @ levels`` for any levels; the MLSE
    detector's branch metrics are built from these weights.
    """
    rs = np.asarray(row_starts, dtype=np.float64)[:, None]
    edges = chip_edges(n_chips, chip_start, chip_period)
    lo = np.maximum(rs, edges[None, :-1])
    hi = np.minimum(rs + exposure, edges[None, 1:])
    return np.clip(hi - lo, 0.0, None) / exposure


#: how close (relative) an ESR must come to an even integer ``2k`` (k >= 2) to count as a Manchester null
NULL_TOLERANCE = 0.05


def manchester_null(esr: float, tol: float = NULL_TOLERANCE) -> int | None:
    """``k`` if the exposure lasts ``k >= 2`` whole Manchester bits to within ``tol`` (ESR ~ 2k), else None.

    Every Manchester bit holds the LED on for exactly half its time, so an exposure of ``k`` whole bits
    starting ``phi`` into bit ``n`` integrates a constant plus ``min(phi, 1 - phi) * (b[n] - b[n + k])``:
    the row signal carries only the differences of bits ``k`` apart.  Each chain ``b[n], b[n+k], ...`` is
    then known only from where a difference is non-zero; an equalizer must resolve it over the whole
    chain (the MLSE trellis does, at a cost of about 2-3 dB; a network that sees 25 bits at a time
    mostly does not).  ``k = 1`` (ESR 2) is no null in practice: neighbouring bits form one chain."""
    if not math.isfinite(esr) or esr <= 0:
        return None
    k = round(esr / 2.0)
    if k >= 2 and abs(esr - 2 * k) <= tol * 2 * k:
        return int(k)
    return None


def off_null_exposures(exposure_us: float, symbol_us: float, tol: float = NULL_TOLERANCE) -> tuple[float, float]:
    """The nearest exposures below and above ``exposure_us`` that are clear of the Manchester null it sits on
    (``manchester_null``), at twice the tolerance."""
    k = manchester_null(exposure_us / symbol_us, tol)
    if k is None:
        return exposure_us, exposure_us
    centre = 2 * k * symbol_us
    return centre * (1 - 2 * tol), centre * (1 + 2 * tol)
