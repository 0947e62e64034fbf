"""The MLP equalizer: Younus et al.'s 1-D network, the baseline the paper compares against.

The ROI's valid rows are z-scored as one 2-D block (as training z-scores a
tall window), averaged over the columns into one column, and the ONNX MLP
(``receiver.equalizers.models``, topology ``"mlp"``, input (N, 1, L)) slides its
500-row dense network one row at a time down that column.  Rows near the ROI's
ends see zero padding (the z-scored mean) where the column runs out.
"""

from __future__ import annotations

import numpy as np

from receiver.equalizers.base import Equalized, finite_levels

from receiver.types import RoiSignal


class MlpEqualizer:
    name = "mlp"

    def __init__(self, model):
        """``model``: a :class:`receiver.equalizers.models.OnnxModel` of topology ``"mlp"``."""
        if getattr(model.info, "topology", None) != "mlp":
            raise ValueError(f"the MLP equalizer needs an mlp model, got {model.info.topology!r}")
        self.model = model

    @property
    def info(self):
        return self.model.info

    def equalize(self, roi: RoiSignal) -> Equalized:
        n = roi.rows
        valid = roi.valid.copy()
        px = np.asarray(roi.pixels, dtype=np.float64)
        use = valid & np.isfinite(px).all(axis=1)
        if n == 0 or not use.any():
            return Equalized(np.full(n, 0.5, np.float32), np.zeros(n, bool), ["no valid rows to equalize"])
        block = px[use]
        mean, std = block.mean(), block.std()
        if not std > 1e-6 * max(1.0, abs(mean)):
            return Equalized(np.full(n, 0.5, np.float32), np.zeros(n, bool),
                             ["the ROI is flat (no variance): nothing to equalize"])
        z = np.where(use[:, None], (np.nan_to_num(px) - mean) / std, 0.0)
        col = z.mean(axis=1).astype(np.float32)[None, None, :]  # (1, 1, rows)
        out = self.model.run(col)[0, 0].astype(np.float64)
        warnings: list[str] = []
        out, bad = finite_levels(out, warnings)
        return Equalized(values=out.astype(np.float32), valid=use & ~bad, warnings=warnings)
