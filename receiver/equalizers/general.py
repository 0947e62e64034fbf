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

from receiver.equalizers import windows as win
from receiver.equalizers.base import Equalized, finite_levels
from receiver.equalizers.cae import WINDOW_COLS, WINDOW_ROWS, CaeEqualizer
from receiver.frontend.resample import RowResampler
from receiver.types import RoiSignal


class FusedPlan:
    """The general equalizer's resampling and windowing as two composed maps, for one ROI height and link.

    Forward: each window sample is a canonical sample, itself a short weighted sum of ROI rows, so the
    windows are read straight from the ROI rows (``(k * 256, taps)`` row indices and weights) without
    the canonical signal in between.  Back: each ROI row's level is a linear interpolation between two
    canonical samples, each the cross-faded mean of the one or two window samples there, so it is one
    weighted sum of at most ``2 * overlap`` window outputs.  The same sums as resampling, splitting,
    merging and resampling back one after another (to float rounding: tests/receiver/test_general_cae.py),
    in a third of the numpy calls.  Used when the ROI holds at least one window and every window is used.
    """

    def __init__(self, rs: RowResampler, starts: np.ndarray, plan: tuple[np.ndarray, np.ndarray]):
        fidx, fw = rs.forward_taps  # (length, T) ROI rows and weights of each canonical sample
        pos = (starts[:, None] + np.arange(WINDOW_ROWS)[None, :]).ravel()  # canonical sample of each window sample
        self.fwd_idx = [np.ascontiguousarray(fidx[pos, t]) for t in range(fidx.shape[1])]
        self.fwd_w = [np.ascontiguousarray(fw[pos, t].astype(np.float32)[:, None]) for t in range(fidx.shape[1])]
        # the cross-fade (the layout's win.merge_plan): canonical sample c = the sum over window samples s
        # at c of out[s] * plan weight
        rows, mw = plan
        order = np.argsort(rows, kind="stable")
        rows, src, mw = rows[order], order, mw[order]
        count = np.bincount(rows, minlength=rs.length)
        depth = int(count.max())
        first = np.concatenate([[0], np.cumsum(count)[:-1]])
        slot = np.arange(rows.size) - first[rows]
        by_src = np.zeros((rs.length, depth), np.int64)
        by_w = np.zeros((rs.length, depth))
        by_src[rows, slot] = src
        by_w[rows, slot] = mw
        bidx, bw = rs.back_taps  # (n_rows, T') canonical samples and weights of each ROI row
        self.back_src = by_src[bidx].reshape(rs.n_rows, -1)  # (n_rows, T' * depth) window samples
        self.back_w = (bw[..., None] * by_w[bidx]).reshape(rs.n_rows, -1)
        self.n_windows = len(starts)

    def windows(self, pixels: np.ndarray) -> np.ndarray:
        """(n_rows, 16) ROI -> (k, 256, 16) windows of its canonical resampling."""
        out = pixels.take(self.fwd_idx[0], axis=0)
        out *= self.fwd_w[0]
        for idx, w in zip(self.fwd_idx[1:], self.fwd_w[1:]):
            part = pixels.take(idx, axis=0)
            part *= w
            out += part
        return out.reshape(self.n_windows, WINDOW_ROWS, -1)

    def back(self, out: np.ndarray) -> np.ndarray:
        """(k, 256) window outputs -> (n_rows,) cross-faded levels on the ROI rows, float32."""
        g = out.reshape(-1).take(self.back_src).astype(np.float64)
        return np.einsum("ij,ij->i", g, self.back_w).astype(np.float32)


class GeneralCaeEqualizer(CaeEqualizer):
    name = "cae"

    def __init__(self, model, windows: int | None = None):
        if not getattr(model.info, "general", None):
            raise ValueError(f"{model.info.path.name} is not a scene-general model (its metadata has no 'general')")
        super().__init__(model, windows)
        self.canonical = float(model.info.general["canonical_rows_per_chip"])
        self._resampler: RowResampler | None = None
        self._fused: tuple[RowResampler, FusedPlan | None] | None = None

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

    def fused_plan(self, rs: RowResampler) -> FusedPlan | None:
        """The composed maps for this resampling (None for an ROI shorter than a window), kept while it stays."""
        if self._fused is None or self._fused[0] is not rs:
            plan = None
            if rs.length >= WINDOW_ROWS:
                starts, _, merge = self._layout(rs.length)
                plan = FusedPlan(rs, starts, merge)
            self._fused = (rs, plan)
        return self._fused[1]

    def equalize(self, roi: RoiSignal) -> Equalized:
        if roi.pixels.shape[1] != WINDOW_COLS:
            raise ValueError(f"the CAE takes {WINDOW_COLS} columns, the ROI has {roi.pixels.shape[1]}")
        rs = self.resampler(roi.rows, roi.link.rows_per_chip)
        plan = self.fused_plan(rs)
        if plan is not None and roi.valid.all():
            z, ok = win.zscore_windows(plan.windows(np.asarray(roi.pixels, dtype=np.float32)))
            if ok.all():
                y = self.model.run_at_esr(z[:, None], float(np.log10(roi.link.esr)))  # (k, 1, 256, 1 or 16)
                warnings: list[str] = []
                values, bad = finite_levels(plan.back(y[:, 0, :, 0] if y.shape[3] == 1 else y[:, 0].mean(axis=2)),
                                            warnings)
                return Equalized(values=values.astype(np.float32, copy=False), valid=~bad, warnings=warnings,
                                 sync_on_header_alone=False)
        pixels = rs.forward(roi.pixels)
        valid = rs.forward_mask(roi.valid)
        eq = self._equalize_rows(pixels, valid, roi)
        values = rs.back(eq.values)
        ok = rs.back_mask(eq.valid) & roi.valid
        return Equalized(values=values.astype(np.float32), valid=ok, warnings=eq.warnings,
                         sync_on_header_alone=eq.sync_on_header_alone)
