"""Column combining: the ROI's columns into one row signal, weighted by their noise.

Used by the MLSE detector, the exposure calibration and the evaluation's
known-channel bound alike.
"""

from __future__ import annotations

import numpy as np

_TINY = 1e-12


def combine_columns(pixels: np.ndarray, valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-weighted combination of the ROI's columns into one row signal.

    Each column is modelled as ``a_m * z + b_m + noise_m`` (one common waveform
    ``z``).  The rank-1 fit gives ``a_m`` (its leading singular vector) and its
    residual, a high-pass of everything the columns do not share, gives each
    column's noise variance ``s_m``; the maximum-ratio weights ``a_m / s_m`` are
    normalised so that the combined signal keeps the scale of an average
    column.

    Returns (signal (rows,), weights (M,)).
    """
    x = np.asarray(pixels, dtype=np.float64)
    rows, m = x.shape
    v = np.ones(rows, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if m == 1 or v.sum() < 8:
        w = np.full(m, 1.0 / m)
        return x @ w, w
    xv = x[v]
    mu = xv.mean(axis=0)
    xc = xv - mu
    # leading right singular vector of the centred columns = the common waveform's per-column gain:
    # the top eigenvector of their M x M Gram matrix (an SVD of the rows x M matrix gives the same
    # vector at 10x the cost single-threaded, and far more where BLAS threads compete for cores)
    ev, vecs = np.linalg.eigh(xc.T @ xc)
    a = vecs[:, -1]
    sv = np.sqrt(np.maximum(ev[::-1], 0.0))
    if a.sum() < 0:
        a = -a
    z = xc @ a
    resid = xc - np.outer(z, a)
    s = resid.var(axis=0) * m / max(m - 1, 1)
    floor = max(float(np.median(s)) * 1e-3, _TINY)
    s = np.maximum(s, floor)
    if not np.all(np.isfinite(a)) or np.any(a <= 0) or sv[0] <= _TINY:
        w = np.full(m, 1.0 / m)
        return x @ w, w
    # scale so that sum_m w_m a_m equals the mean column gain: the signal keeps a column's units
    w = a / s
    w = w * (a.mean() / max(float(w @ a), _TINY))
    return x @ w, w
