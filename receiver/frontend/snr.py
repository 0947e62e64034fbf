"""The scene's SNR measured from the frames themselves (docs/spec.md section 1's definition, estimated).

``SNR_dB = 10 log10(mean(s^2) / sigma^2)`` per pixel in the linear domain.  The ROI's columns see
the same chips (the column band is a few pixels of one source), so the difference of two columns
is almost pure noise: its mean square is ``2 sigma^2 (1 - rho)``, with ``rho`` the correlation of
the two columns' noise.  The signal power is the ROI's mean square less ``sigma^2``.  Only the lit
rows count; no equalizer is needed.

**Correlated pixel noise.**  occ-sim's pixels have independent noise (``rho = 0``), and so did the
scenes the validation table was measured on.  A real camera's processed stream does not:
demosaicing, the ISP's denoising and JPEG spread each pixel's noise over its neighbours, so
neighbouring columns share noise.  Two effects follow, and both would make a scene look better
than it is: differences of *neighbouring* columns see only ``2 sigma^2 (1 - rho(1))`` (a
[1, 2, 1] / 4 demosaic-like blur: rho(1) = 0.67, read 4.8 dB high), and averaging the ROI's
columns, which every equalizer does in effect, removes less noise than it does for independent
pixels.  So ``sigma^2`` is read from columns ``FAR_LAGS`` apart, where such filters no longer
reach; ``rho`` at lags 1-3 from the nearer pairs; and the SNR that ``auto`` compares with the table
(:attr:`NoiseEstimate.effective_db`) is the per-pixel SNR of *independent* pixels whose column mean
is as noisy as this ROI's.  With independent noise the two are the same; a scene with negatively
correlated noise (sharpening) is never read better than per pixel.  ``tests/receiver/test_snr.py``
checks both on ROIs of known noise (within 0.4 dB); the neighbour-difference estimate it replaced
read demosaic-like ROIs 8.8 dB above their effective SNR.

Every sum comes from the columns' Gram matrix (one BLAS call, no rows x columns temporaries):
about 75 us a frame on the x86-64 VM of docs/speed.md, where the plain neighbour-difference form
took 125-180 us.

The ROI is background-subtracted and fall-off compensated, so the estimate leaves out the dim
background's share of ``s`` (the ``s`` of docs/spec.md includes the DC level): occ-sim scenes read
0.6-1.0 dB low for it.  Measured against occ-sim's SNR in docs/auto.md.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from receiver.types import RoiSignal, proven_finite


# Columns [lo, hi) apart are taken as having uncorrelated noise, and the per-pixel noise variance is
# read there; nearer pairs (1 .. lo - 1 apart: a demosaic, an ISP's small denoise kernel) may correlate.
FAR_LAGS = (4, 8)


@dataclass(frozen=True)
class NoiseEstimate:
    """What :func:`noise_estimate` read from one ROI."""

    per_pixel_db: float  # SPEC's per-pixel SNR: mean(s^2) / sigma^2
    effective_db: float  # the per-pixel SNR of independent pixel noise with the same column-mean noise
    correlation: tuple[float, ...]  # the noise's correlation between columns 1 .. FAR_LAGS[0] - 1 apart


@functools.lru_cache(maxsize=8)
def _lag_taps(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Flat indices and weights that average an (m, m) matrix's k-th upper diagonal, k = 1 .. FAR_LAGS[1] - 1."""
    ks = range(1, min(FAR_LAGS[1], m))
    idx = np.zeros((len(ks), m - 1), np.int64)
    w = np.zeros((len(ks), m - 1))
    for i, k in enumerate(ks):
        j = np.arange(m - k)
        idx[i, : m - k] = j * (m + 1) + k
        w[i, : m - k] = 1.0 / (m - k)
    return idx, w


def noise_estimate(roi: RoiSignal) -> NoiseEstimate | None:
    """The ROI's SNR per pixel and as the equalizers see it, or None when it cannot be told."""
    px = np.asarray(roi.pixels)
    if px.ndim != 2 or px.shape[1] < 2:
        return None
    lo, hi = 0, px.shape[0]
    if roi.lit is not None:
        lo, hi = max(0, roi.lit[0]), max(0, min(hi, roi.lit[1]))
    x = np.asarray(px[lo:hi], dtype=np.float64)  # a copy of the lit rows only
    valid = np.asarray(roi.valid, dtype=bool)[lo:hi]
    if not valid.all():
        x = x[valid]
    c = np.ones(x.shape[0]) @ x  # column sums: finite unless some pixel is not
    if not proven_finite(c):  # rare: drop the rows that hold a NaN or inf
        x = x[np.all(np.isfinite(x), axis=1)]
        c = np.ones(x.shape[0]) @ x
    n, m = x.shape
    if n < 16:
        return None
    # d[j, k]: mean square of column j minus column k, each column's mean removed (a fixed gain step
    # between two columns is not noise): 2 sigma^2 (1 - rho(|j - k|)) where only noise differs.
    # Every one comes from the columns' Gram matrix (one BLAS call, no rows x columns temporaries).
    g = x.T @ x
    mu = c / n
    diag = np.diagonal(g)
    d = (diag[:, None] + diag[None, :] - 2.0 * g) / n - np.square(mu[:, None] - mu[None, :])
    idx, w = _lag_taps(m)
    lag = list((d.ravel()[idx] * w).sum(axis=1) / 2.0)  # sigma^2 (1 - rho(k)), k = 1 .. min(7, m - 1)
    if m > FAR_LAGS[0]:
        far = range(FAR_LAGS[0], min(FAR_LAGS[1], m))  # their mean, weighted by the pairs at each lag
        sigma2 = sum(lag[k - 1] * (m - k) for k in far) / sum(m - k for k in far)
        near = range(1, FAR_LAGS[0])
    else:  # too few columns to tell correlated noise: neighbours taken as independent
        sigma2, near = lag[0], range(1, 1)
    power = float(np.add.reduce(diag)) / (n * m) - sigma2
    if not (sigma2 > 0 and power > 0 and math.isfinite(sigma2) and math.isfinite(power)):
        return None
    rho = tuple(1.0 - lag[k - 1] / sigma2 for k in near)
    # the column mean's noise over independent pixels' (>= 1: never read a scene better than per pixel)
    factor = max(1.0, 1.0 + 2.0 / m * sum((m - k) * r for k, r in zip(near, rho)))
    per_pixel = 10.0 * math.log10(power / sigma2)
    return NoiseEstimate(per_pixel, per_pixel - 10.0 * math.log10(factor), rho)


def estimate_snr_db(roi: RoiSignal) -> float | None:
    """The scene's SNR as ``auto`` compares it with the validation table: :attr:`NoiseEstimate.effective_db`."""
    est = noise_estimate(roi)
    return None if est is None else est.effective_db
