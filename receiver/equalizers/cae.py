"""The CAE equalizer: the paper's convolutional autoencoder, run by onnxruntime.

The ROI's rows are split into overlapping 256-row windows of M = 16 columns,
each window is z-scored, all of a frame's windows go through onnxruntime in one
call, the outputs are averaged over the columns and merged with linear
cross-fades.  A window without variance is flagged and left out, never divided
by zero.
"""

from __future__ import annotations

import numpy as np

from receiver.equalizers import windows as win
from receiver.equalizers.base import Equalized, finite_levels
from receiver.types import RoiSignal

WINDOW_ROWS = 256
WINDOW_COLS = 16


class CaeEqualizer:
    name = "cae"

    def __init__(self, model, windows: int | None = None):
        """``model``: a :class:`receiver.equalizers.models.OnnxModel` (anything with ``.run`` and ``.info``).

        ``windows``: run exactly this many windows per frame (the paper's configuration is six
        per 1080-row frame); default: as few as cover the ROI's rows with their overlaps.
        """
        self.model = model
        self.windows = windows
        self._layout_key: int | None = None
        # window starts, merge weights and the merge's plan when every window is used
        self._layout_cache: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]] | None = None

    @property
    def info(self):
        return self.model.info

    def _layout(self, n: int) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Window starts and merge weights for an ROI of ``n`` rows (kept: ROIs rarely change height)."""
        cache = self._layout_cache
        if cache is None or self._layout_key != n:
            starts = win.window_starts(n, WINDOW_ROWS, count=self.windows)
            weights = win.window_weights(starts, n, WINDOW_ROWS)
            cache = self._layout_cache = (starts, weights, win.merge_plan(starts, n, weights))
            self._layout_key = n
        return cache

    def _inputs(self, z: np.ndarray, roi: RoiSignal) -> np.ndarray:
        """The model's input for z-scored windows (k, 256, 16): (k, 1, 256, 16)."""
        return z[:, None]

    def equalize(self, roi: RoiSignal) -> Equalized:
        if roi.pixels.shape[1] != WINDOW_COLS:
            raise ValueError(f"the CAE takes {WINDOW_COLS} columns, the ROI has {roi.pixels.shape[1]}")
        return self._equalize_rows(roi.pixels, roi.valid.copy(), roi)

    def _equalize_rows(self, pixels: np.ndarray, valid: np.ndarray, roi: RoiSignal) -> Equalized:
        """Windows over ``pixels`` (n, 16), the model, the cross-faded merge: one level per row of ``pixels``."""
        n = pixels.shape[0]
        starts, weights, plan = self._layout(n)
        segs = win.split(pixels, starts, WINDOW_ROWS)  # (k, 256, 16)
        z, ok = win.zscore_windows(segs)
        warnings: list[str] = []
        if not ok.any():
            return Equalized(
                values=np.full(n, 0.5, np.float32),
                valid=np.zeros(n, bool),
                warnings=["every window is flat (no variance): nothing to equalize"],
            )
        every = bool(ok.all())
        y = self.model.run(self._inputs(z if every else z[ok], roi))  # (k_ok, 1, 256, 16 or 1)
        # chip level per row: the mean over the output's columns (one column: itself)
        prof = y[:, 0, :, 0] if y.shape[3] == 1 else y[:, 0] @ np.full(y.shape[3], 1.0 / y.shape[3], y.dtype)
        if every:
            out = prof
        else:
            out = np.full((len(starts), WINDOW_ROWS), 0.5, dtype=prof.dtype)
            out[ok] = prof
        if not every:
            warnings.append(f"{int((~ok).sum())} of {len(ok)} windows have no variance (flat, dark or saturated)")
            covered = np.zeros(n, bool)
            for s, good in zip(starts, ok):
                if good:
                    covered[s : s + WINDOW_ROWS] = True
            valid &= covered
        if every:
            values = win.merge_planned(out, plan, n)
        else:
            values = win.merge(out, starts, n, weights * ok[:, None])
        values, bad = finite_levels(values, warnings)
        valid &= ~bad
        # a CAE restores the trailer before each header: sync needs the header alone only at the
        # source's top edge (measured on the reference scenes, docs/speed.md)
        return Equalized(values=values.astype(np.float32), valid=valid, warnings=warnings, sync_on_header_alone=False)
