"""Younus et al.'s MLP baseline: ``taps`` pixels along a column -> ``hidden`` (ReLU) -> 1 (sigmoid)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from torch import nn

from .. import data
from ..generator import GeneratorConfig
from .base import Family


@dataclass(frozen=True)
class MLPConfig:
    taps: int = 500  # the paper's
    hidden: int = 200
    name: str = "mlp"

    def to_dict(self) -> dict:
        return {"taps": self.taps, "hidden": self.hidden}

    @staticmethod
    def from_dict(d: dict) -> "MLPConfig":
        return MLPConfig(int(d.get("taps", 500)), int(d.get("hidden", 200)))


class MLPEqualizer(nn.Module):
    """The MLP, written as a 1-D convolution (``Conv1d(1, hidden, taps)`` then a 1x1 ``Conv1d(hidden, 1)``).

    It slides one row at a time down a column: mathematically the same dense
    network evaluated at every row, but one call for the whole column.  Input
    (N, 1, L) with L >= taps (one z-scored column, or the column mean of a
    window); output (N, 1, L - taps + 1): the chip level at the row ``taps // 2``
    rows below each window's first row ('valid' mode, centred).
    """

    def __init__(self, cfg: MLPConfig = MLPConfig()):
        super().__init__()
        self.cfg = cfg
        self.taps = cfg.taps
        self.hidden_units = cfg.hidden
        self.hidden = nn.Conv1d(1, cfg.hidden, cfg.taps)
        self.out = nn.Conv1d(cfg.hidden, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.out(torch.relu(self.hidden(x))))


class _MLPColumn(nn.Module):
    """The MLP as exported: (N, 1, L) -> (N, 1, L), zero-padded so every row gets a value."""

    def __init__(self, mlp: MLPEqualizer):
        super().__init__()
        self.mlp = mlp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.mlp.taps
        return self.mlp(nn.functional.pad(x, ((t - 1) // 2, t // 2)))


def tall_split(gcfg: GeneratorConfig, pairs: int, val_fraction: float, seed: int, taps: int = 500) -> data.Split:
    """Training pairs for the MLP: inputs of 256 + taps - 1 rows, targets cropped to the 256 rows it answers for."""
    rows = gcfg.rows
    sp = data.make_split(replace(gcfg, rows=rows + taps - 1), pairs, val_fraction, seed, chunk=1000)
    lo = (taps - 1) // 2

    def crop(y: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(y[:, :, lo : lo + rows])

    return data.Split(sp.x_train, crop(sp.y_train), sp.x_val, crop(sp.y_val))


class MLPFamily(Family):
    name = "mlp"
    module_type = MLPEqualizer
    config_type = MLPConfig
    same_rows = False
    onnx_prefix = "mlp."

    def card_fields(self, model: nn.Module) -> dict:
        fields = super().card_fields(model)
        return fields | {"input": "(N,1,L) float32: one column, z-scored per window"}

    def predict(self, model: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """The column mean of a tall window of ``rows + taps - 1`` rows in, its ``rows`` central rows out (the
        row ``(taps - 1) // 2`` below each span's first row), so it always has real context, as on a full column."""
        out = model(x.mean(dim=3))  # (N, 1, rows_in - taps + 1)
        return out[..., None].expand(-1, -1, -1, x.shape[3])

    def make_split(self, model: nn.Module, gcfg: GeneratorConfig, pairs: int, val_fraction: float,
                   seed: int) -> data.Split:
        assert isinstance(model, MLPEqualizer)
        return tall_split(gcfg, pairs, val_fraction, seed, model.taps)

    def export_graph(self, model: nn.Module) -> tuple[nn.Module, torch.Tensor, dict]:
        assert isinstance(model, MLPEqualizer)
        axes = {"input": {0: "batch", 2: "rows"}, "output": {0: "batch", 2: "rows"}}
        return _MLPColumn(model).eval(), torch.zeros(2, 1, 256), axes


FAMILY = MLPFamily()
