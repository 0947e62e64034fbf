"""The plain equalizer (``none``): standardise and threshold, for comparison.

Columns are averaged, each 256-row window is standardised, and the signal is
moved by half the exposure (the delay of the exposure's moving average)
so its rows follow the equalizer convention.  ``0.5 + 0.5 tanh(z)`` keeps the
decision at the window's mean and the value in 0..1.
"""

from __future__ import annotations

import numpy as np

from receiver.equalizers import windows as win
from receiver.equalizers.base import Equalized
from receiver.types import RoiSignal


TRAIN_TOLERANCE_BITS = 0.95


class PlainEqualizer:
    name = "none"

    def equalize(self, roi: RoiSignal) -> Equalized:
        x = roi.pixels.mean(axis=1).astype(np.float64)
        n = roi.rows
        starts = win.window_starts(n)
        w = win.window_weights(starts, n)
        seg = win.split(x[:, None], starts)[..., 0]
        z, ok = win.zscore_windows(seg)
        out = 0.5 + 0.5 * np.tanh(z)
        merged = win.merge(out, starts, n, w * ok[:, None])
        valid = roi.valid.copy()
        warnings = []
        if not ok.all():
            warnings.append(f"{int((~ok).sum())} of {len(ok)} windows have no variance (flat, dark or saturated)")
            flat = np.zeros(n, dtype=bool)
            for s, good in zip(starts, ok):
                if not good:
                    flat[s : s + 256] = True
            for s, good in zip(starts, ok):
                if good:
                    flat[s : s + 256] = False
            valid &= ~flat
        # row j averages [t_j, t_j + t_exp): it best shows the chip level at t_j + t_exp / 2
        shift = 0.5 * roi.link.exposure_rows
        rows = np.arange(n, dtype=np.float64)
        values = np.interp(rows - shift, rows, merged)  # the first rows repeat the edge value
        # a threshold on the smeared rows places a packet's start only to within about +-0.43 bit at ESR
        # 2.5 (occ-rx validate's scenes: two correct packets of one ROI up to 0.86 bit off each other's
        # train), so the decoder's train check allows nearly a bit: it still drops decodes shifted by
        # whole bits
        return Equalized(values=values.astype(np.float32), valid=valid, warnings=warnings,
                         train_tolerance_bits=TRAIN_TOLERANCE_BITS)
