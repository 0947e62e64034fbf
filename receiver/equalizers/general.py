"""The scene-general CAE equalizer (``--equalizer cae``): one model for any exposure and row period.

The ROI's rows are resampled to the model's canonical rows per chip
(``receiver.frontend.resample``, the same code that made the training windows), cut into the
usual overlapping 256x16 windows, z-scored, given a second constant plane with
``log10(ESR)`` of the link's exposure (declared or calibrated), run through onnxruntime in one
call, cross-faded, and mapped back onto the ROI's own rows, so the output keeps the
equalizer contract (``receiver.equalizers.base``: one chip level per ROI row).

The model's card says in which ESR and rows-per-chip range it was trained and validated;
``receiver.equalizers.models.check_general_scene`` turns that into a warning (outside the
validated range) or a refusal (a scene it cannot serve).  The pipeline asks it once per link.
"""

from __future__ import annotations

import numpy as np

from receiver.equalizers.base import Equalized
from receiver.equalizers.cae import WINDOW_COLS, CaeEqualizer
from receiver.frontend.resample import RowResampler
from receiver.types import RoiSignal


class GeneralCaeEqualizer(CaeEqualizer):
    name = "cae"

    def __init__(self, model, windows: int | None = None):
        if not getattr(model.info, "general", None):
            raise ValueError(f"{model.info.path.name} is not a scene-general model (its metadata has no 'general')")
        super().__init__(model, windows)
        self.canonical = float(model.info.general["canonical_rows_per_chip"])
        self._resampler: RowResampler | None = None

    def resampler(self, n_rows: int, rows_per_chip: float) -> RowResampler:
        """The ROI <-> canonical resampling for this ROI height and link (kept while they stay)."""
        r = self._resampler
        if r is None or r.n_rows != n_rows or abs(r.rows_per_chip - rows_per_chip) > 1e-9:
            r = self._resampler = RowResampler(n_rows, rows_per_chip, self.canonical)
        return r

    def _inputs(self, z: np.ndarray, roi: RoiSignal) -> np.ndarray:
        x = np.empty((len(z), 2) + z.shape[1:], np.float32)
        x[:, 0] = z
        x[:, 1] = np.float32(np.log10(roi.link.esr))
        return x

    def equalize(self, roi: RoiSignal) -> Equalized:
        if roi.pixels.shape[1] != WINDOW_COLS:
            raise ValueError(f"the CAE takes {WINDOW_COLS} columns, the ROI has {roi.pixels.shape[1]}")
        rs = self.resampler(roi.rows, roi.link.rows_per_chip)
        pixels = rs.forward(roi.pixels)
        valid = rs.forward_mask(roi.valid)
        eq = self._equalize_rows(pixels, valid, roi)
        values = rs.back(eq.values)
        ok = rs.back_mask(eq.valid) & roi.valid
        return Equalized(values=values.astype(np.float32), valid=ok, warnings=eq.warnings,
                         sync_on_header_alone=eq.sync_on_header_alone)
