"""The scene's SNR measured from the frames themselves (docs/spec.md section 1's definition, estimated).

``SNR_dB = 10 log10(mean(s^2) / sigma^2)`` per pixel in the linear domain.  The ROI's columns see
the same chips (the column band is a few pixels of one source), so the difference of two
neighbouring columns is almost pure noise: its variance is ``2 sigma^2``.  The signal power is the
ROI's mean square less ``sigma^2``.  Only the lit rows count; no equalizer is needed, so the
estimate costs two passes over 16 x ~1,000 values (a few tens of microseconds).

The ROI is background-subtracted and fall-off compensated, so the estimate leaves out the dim
background's share of ``s`` (the ``s`` of docs/spec.md includes the DC level): occ-sim scenes read about 0.3 dB
low for it.  Measured against occ-sim's SNR in docs/auto.md.
"""

from __future__ import annotations

import math

import numpy as np

from receiver.types import RoiSignal


def estimate_snr_db(roi: RoiSignal) -> float | None:
    """Per-pixel camera-domain SNR of the ROI's lit rows, or None when it cannot be told."""
    px = np.asarray(roi.pixels, dtype=np.float64)
    if px.ndim != 2 or px.shape[1] < 2:
        return None
    rows = np.asarray(roi.valid, dtype=bool).copy()
    if roi.lit is not None:
        lit = np.zeros(px.shape[0], dtype=bool)
        lit[max(0, roi.lit[0]) : max(0, roi.lit[1])] = True
        rows &= lit
    rows &= np.all(np.isfinite(px), axis=1)
    x = px[rows]
    if x.shape[0] < 16:
        return None
    d = np.diff(x, axis=1)
    d -= d.mean(axis=0, keepdims=True)  # a fixed gain step between two columns is not noise
    noise = float(np.mean(d * d)) / 2.0
    power = float(np.mean(x * x)) - noise
    if not (noise > 0 and power > 0 and math.isfinite(noise) and math.isfinite(power)):
        return None
    return 10.0 * math.log10(power / noise)
