"""Overlapping 256-row windows over an ROI and their cross-faded merge.

Windows overlap by enough that the ~10 rows of edge artefacts of a window never
reach the merged result: each window's weight is zero over its outer
``margin`` rows (except at the ROI's own ends) and ramps linearly over the next
``fade`` rows.
"""

from __future__ import annotations

import numpy as np


def window_starts(n_rows: int, length: int = 256, margin: int = 12, fade: int = 16,
                  count: int | None = None) -> np.ndarray:
    """Evenly spread window starts covering ``n_rows`` (a single window when the ROI is short).

    ``count``: use exactly this many windows (e.g. the paper's six per frame), never fewer
    than covering the rows needs.
    """
    if n_rows <= length:
        return np.zeros(count or 1, dtype=int)
    max_stride = length - 2 * margin - fade
    need = int(np.ceil((n_rows - length) / max_stride)) + 1
    return np.round(np.linspace(0, n_rows - length, max(need, count or 0))).astype(int)


def window_weights(starts: np.ndarray, n_rows: int, length: int = 256, margin: int = 12, fade: int = 16) -> np.ndarray:
    """(n_windows, length) merge weights."""
    j = np.arange(length, dtype=np.float64)
    ramp_up = np.clip((j - margin + 1) / (fade + 1), 0.0, 1.0)
    ramp_dn = ramp_up[::-1]
    w = np.empty((len(starts), length))
    for i, s in enumerate(starts):
        first = s == starts[0]
        last = s == starts[-1]
        w[i] = (1.0 if first else ramp_up) * (1.0 if last else ramp_dn)
    return w


def split(signal: np.ndarray, starts: np.ndarray, length: int = 256) -> np.ndarray:
    """(rows, M) -> (n_windows, length, M); a short ROI is padded with its mean."""
    rows = signal.shape[0]
    if rows < length:
        pad = np.full((length - rows,) + signal.shape[1:], signal.mean(), dtype=signal.dtype)
        signal = np.concatenate([signal, pad])
    idx = starts[:, None] + np.arange(length)[None, :]
    return np.take(signal, idx, axis=0)  # signal[idx], without fancy indexing's overhead


def merge(outputs: np.ndarray, starts: np.ndarray, n_rows: int, weights: np.ndarray) -> np.ndarray:
    """(n_windows, length) window outputs -> (n_rows,) cross-faded signal."""
    length = outputs.shape[1]
    total = np.zeros(max(n_rows, length))
    wsum = np.zeros_like(total)
    for out, w, s in zip(outputs, weights, starts):
        total[s : s + length] += w * out
        wsum[s : s + length] += w
    return (total / np.maximum(wsum, 1e-12))[:n_rows]


def merge_plan(starts: np.ndarray, n_rows: int, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What :func:`merge` computes for one layout, once: every window sample's row and its weight
    divided by the weights summed at that row.  Then :func:`merge_planned` is one weighted count."""
    length = weights.shape[1]
    rows = starts[:, None] + np.arange(length)[None, :]
    wsum = np.bincount(rows.ravel(), weights=weights.ravel(), minlength=max(n_rows, length))
    return rows.ravel(), (weights / np.maximum(wsum[rows], 1e-12)).ravel()


def merge_planned(outputs: np.ndarray, plan: tuple[np.ndarray, np.ndarray], n_rows: int) -> np.ndarray:
    """:func:`merge` of (n_windows, length) outputs with the plan of their layout (:func:`merge_plan`)."""
    rows, w = plan
    return np.bincount(rows, weights=outputs.ravel() * w, minlength=n_rows)[:n_rows]


def _standardized(x: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z-scored float32 windows, their means, their standard deviations), each statistic taken once."""
    x = np.asarray(x, dtype=np.float32)
    axes = tuple(range(1, x.ndim))
    count = np.float32(x[0].size if len(x) else 1)
    # np.mean's own steps (a float32 sum, divided by the count), without its Python-level wrapper
    mean = np.add.reduce(x, axis=axes, keepdims=True)
    mean /= count
    d = x - mean
    std = np.add.reduce(np.square(d), axis=axes, keepdims=True)
    std /= count
    np.sqrt(std, out=std)
    d /= np.maximum(std, eps)
    return d, mean, std


def zscore(x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Each window (all axes but the first) to mean 0, std 1, float32; a flat window becomes 0.

    The one definition of the models' input normalisation (docs/spec.md, model cards): the
    trainer's data, the chip check and the int8 calibration, ``OnnxModel.run(standardize=True)``
    and, through :func:`zscore_windows`, the equalizers all call it.  Idempotent up to rounding.
    """
    return _standardized(x, eps)[0]


def zscore_windows(windows: np.ndarray, min_std: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """:func:`zscore` plus ``ok`` (n,), False for windows without variance (never to be decoded)."""
    z, mean, std = _standardized(windows, 1e-6)
    ok = (std > min_std * np.maximum(1.0, np.abs(mean))).reshape(len(z))
    return z, ok
