"""The chip-accuracy check of an exported model: the bar every shipped model passes.

The model is run through onnxruntime (as the receiver runs it) on fresh
synthetic windows of its own exposure at high SNR; at least ``CHECK_BAR`` of
``CHECK_CHIPS`` hard chip decisions must be right.  The figure goes into the
model's card (``chip_check``).  Needs no torch.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from receiver.equalizers.models import load_onnx
from receiver.equalizers.windows import zscore

from . import data

CHECK_SNR_DB = 30.0  # camera domain, "high SNR" for the shipped-model check
CHECK_CHIPS = 20_000
CHECK_BAR = 0.999
MLP_TAPS = 500


def measure_chip_accuracy(model_path: str | Path, n_chips: int = CHECK_CHIPS, snr_db: float = CHECK_SNR_DB,
                          seed: int = 12345, threads: int = 1) -> dict:
    """Hard-chip accuracy of an ONNX model on fresh synthetic windows of its own exposure.

    Windows come from the paper's generator (camera-domain SNR ``snr_db``), are
    z-scored and run through onnxruntime; each chip wholly inside a window is
    decided from the mean output over its central rows (``data.chip_decisions``).
    For the MLP the window's column mean is run as one column.
    """
    m = load_onnx(model_path, threads=threads)
    info = m.info
    cfg = data.make_config(info.exposure_us, info.row_period_us, info.symbol_us, (snr_db, snr_db), "camera")
    mlp = info.topology == "mlp"
    lo = (MLP_TAPS - 1) // 2
    if mlp:  # tall windows: the MLP answers for the central 256 rows with full context
        cfg = replace(cfg, rows=cfg.rows + MLP_TAPS - 1)
    right = total = windows = 0
    sq = 0.0
    k = 0
    while total < n_chips:
        x, y, truth = data.generate_with_truth(cfg, 200, seed=seed + k)
        z = zscore(x)
        if mlp:
            out = m.run(z.mean(axis=3))[..., None]
            truth.inside &= (truth.first_row >= lo) & (truth.first_row + truth.rows_per_chip <= lo + 256)
            sq += float(((out[:, :, lo : lo + 256] - y[:, :, lo : lo + 256, :1]) ** 2).mean()) * len(x)
        else:
            out = np.concatenate([m.run(z[i : i + 100]) for i in range(0, len(z), 100)])
            sq += float(((out - y) ** 2).mean()) * len(x)
        windows += len(x)
        dec, tru = data.chip_decisions(out, truth)
        right += int((dec == tru).sum())
        total += int(dec.size)
        k += 1
    return {"chips": total, "errors": total - right, "accuracy": right / total, "mse": sq / windows,
            "windows": windows, "snr_db": snr_db,
            "snr_domain": "camera", "seed": seed}


def chip_check(model_path: str | Path, threads: int = 1) -> dict:
    """The card's ``chip_check``: the measurement at the shipped-model bar, with the bar and the verdict."""
    acc = measure_chip_accuracy(model_path, threads=threads)
    acc["bar"] = CHECK_BAR
    acc["passed"] = acc["accuracy"] >= CHECK_BAR
    return acc
