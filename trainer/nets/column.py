"""The column-combining CAEs (cae1d, cae1d-lite): they take the paper's 256x16 windows, then work in one dimension.

Every column of the ROI carries the same rolling-shutter signal, so the first
layer is a convolution whose kernel spans all 16 columns ("valid" across the
columns, "same" along the rows): it learns the column weighting and the first
row filter at once and leaves a (C, 256, 1) feature map.  The rest of the
autoencoder is the paper's layout (Conv/ReLU/MaxPool encoder, Conv/ReLU/
UpSampling decoder, 1-filter sigmoid head) with row-only kernels (k x 1) and
row-only pooling (2 x 1).  cae1d broadcasts the head's (N, 1, 256, 1) output
back to (N, 1, 256, 16) inside the graph; cae1d-lite returns the one column
(``out_columns=1``), which the receiver's CAE equalizer also accepts.

cae1d costs about 5.4 M multiply-accumulates per window against the two-stage
CAE's 46.8 M (``macs_per_window``); docs/speed.md has the measured figures.
occ-train trains them like the other topologies, with the edge augmentation of
``trainer.data.edge_augment`` on by default (the registry's ``edge_fraction``)
and the loss taken on the head's one column (``ColumnCAE.profile``):

    occ-train --topology cae1d --exposure-us 444             # -> models/cae1d_444us.onnx + .json
    occ-train --topology cae1d --exposure-us 161 --init-from models/cae1d_444us.onnx   # fine-tune

The shipped models' cards (models/cae1d_*.json) record their exact commands.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from .base import INPUT_DOC, WINDOW, Family, conv_same


@dataclass(frozen=True)
class CAE1DConfig:
    """``filters[i]``/``kernels[i]`` (rows) per encoder stage, each followed by a (2 x 1) max-pool.

    Stage 0's kernel spans all the window's columns.  The decoder mirrors the
    encoder (reverse order, same filters and kernels, (2 x 1) upsampling).
    """

    filters: tuple[int, ...] = (24, 48, 48)
    kernels: tuple[int, ...] = (9, 7, 5)
    out_kernel: int = 9
    name: str = "cae1d"
    out_columns: int = 16  # 16: the head is broadcast to the window's columns in the graph; 1: one column

    def to_dict(self) -> dict:
        d = asdict(self)
        d["filters"], d["kernels"] = list(self.filters), list(self.kernels)
        if self.out_columns == WINDOW[1]:
            del d["out_columns"]  # the broadcast head: as the cards written before the field existed
        return d

    @staticmethod
    def from_dict(d: dict) -> "CAE1DConfig":
        return CAE1DConfig(tuple(int(f) for f in d["filters"]), tuple(int(k) for k in d["kernels"]),
                           int(d["out_kernel"]), d.get("name", "cae1d"), int(d.get("out_columns", WINDOW[1])))


CAE1D = CAE1DConfig()
# a cheaper layout that keeps cae1d's receptive field (row kernels 9, 7, 5 over three stages):
# two thirds of the filters, a 5-row head (it still interpolates the last 2x upsampling) and one
# output column (no in-graph broadcast); chosen on onnxruntime int8 timings, docs/speed.md
CAE1D_LITE = CAE1DConfig(filters=(16, 32, 32), kernels=(9, 7, 5), out_kernel=5, name="cae1d-lite", out_columns=1)


class ColumnCAE(nn.Module):
    """(N, 1, 256, 16) z-scored windows -> (N, 1, 256, 16) sigmoid chip levels (identical columns), or one column."""

    def __init__(self, cfg: CAE1DConfig = CAE1D, cols: int = WINDOW[1]):
        super().__init__()
        self.cfg = cfg
        self.cols = cols
        layers: list[nn.Module] = []
        cin, width = 1, cols
        for f, k in zip(cfg.filters, cfg.kernels):
            layers += [conv_same(cin, f, (k, width), valid_columns=True), nn.ReLU(), nn.MaxPool2d((2, 1), (2, 1))]
            cin, width = f, 1
        self.encoder = nn.Sequential(*layers)
        layers = []
        for f, k in zip(reversed(cfg.filters), reversed(cfg.kernels)):
            layers += [conv_same(cin, f, (k, 1), transposed=True, valid_columns=True), nn.ReLU(),
                       nn.Upsample(scale_factor=(2.0, 1.0), mode="nearest")]
            cin = f
        self.decoder = nn.Sequential(*layers)
        self.head = nn.Sequential(conv_same(cin, 1, (cfg.out_kernel, 1), valid_columns=True), nn.Sigmoid())

    def profile(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 1, rows, cols) -> (N, 1, rows, 1): the chip level per row."""
        return self.head(self.decoder(self.encoder(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.profile(x)
        return y.expand(-1, -1, -1, self.cols) if self.cfg.out_columns > 1 else y


def macs_per_window(cfg: CAE1DConfig = CAE1D, rows: int = WINDOW[0], cols: int = WINDOW[1]) -> int:
    """Multiply-accumulates of one window through the convolutions (pooling, ReLU, sigmoid not counted)."""
    macs, cin, r, width = 0, 1, rows, cols
    for f, k in zip(cfg.filters, cfg.kernels):
        macs += r * f * cin * k * width
        cin, width, r = f, 1, r // 2
    for f, k in zip(reversed(cfg.filters), reversed(cfg.kernels)):
        macs += r * f * cin * k
        cin, r = f, r * 2
    return macs + r * cin * cfg.out_kernel


LAYOUT = ("Conv (k x 16, valid across columns) then row-only Conv/MaxPool 2x1 encoder, Conv/Upsample 2x1 decoder, "
          "sigmoid head broadcast to 16 columns")
OUTPUT = ("same shape as input (all 16 columns equal): sigmoid chip level at the start of each row's "
          "exposure")
OUTPUT_ONE_COLUMN = ("(N, 1, 256, 1): the sigmoid chip level at the start of each row's exposure, once per row "
                     "(every column carries the same signal)")


class ColumnFamily(Family):
    name = "cae1d"
    module_type = ColumnCAE
    config_type = CAE1DConfig

    def card_fields(self, model: nn.Module) -> dict:
        assert isinstance(model, ColumnCAE)
        one = model.cfg.out_columns == 1
        layout = LAYOUT.replace("broadcast to 16 columns", "one output column") if one else LAYOUT
        return {"architecture": model.cfg.to_dict() | {"layout": layout}, "input": INPUT_DOC,
                "macs_per_window": macs_per_window(model.cfg), "output": OUTPUT_ONE_COLUMN if one else OUTPUT}

    def loss_pair(self, model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The head's one column against one target column (all the target's columns are equal)."""
        assert isinstance(model, ColumnCAE)
        return model.profile(x), y[..., :1]


FAMILY = ColumnFamily()
