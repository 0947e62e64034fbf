"""The paper's convolutional autoencoders (docs/spec.md, "CAE topologies"): the 2-D family.

Every layer is stride 1 with Keras-style "same" padding (``base.same_padding``);
the decoder's "TConv" layers are convolutions with the transposed layer's padding.
Input: (N, 1, 256, 16), z-scored per window.  Output: same shape, sigmoid chip
levels (the training-target convention of ``trainer.generator``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from .base import WINDOW, Family, conv_same


@dataclass(frozen=True)
class Stage:
    filters: int
    kernel: tuple[int, int]  # rows x columns
    pool: tuple[int, int]  # rows x columns


@dataclass(frozen=True)
class CAEConfig:
    """An encoder of ``stages``; the decoder mirrors it (reverse order, same kernels/filters)."""

    stages: tuple[Stage, ...]
    out_kernel: tuple[int, int]
    name: str = "cae"

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "CAEConfig":
        stages = tuple(Stage(int(s["filters"]), (int(s["kernel"][0]), int(s["kernel"][1])),
                             (int(s["pool"][0]), int(s["pool"][1]))) for s in d["stages"])
        out = (int(d["out_kernel"][0]), int(d["out_kernel"][1]))
        return CAEConfig(stages=stages, out_kernel=out, name=d.get("name", "cae"))


# docs/spec.md, the reading of the paper's Table 3 that gives its parameter counts (79,185 and 114,689).
CAE2 = CAEConfig(
    stages=(Stage(16, (4, 5), (2, 2)), Stage(56, (5, 3), (2, 2))),
    out_kernel=(4, 5),
    name="cae2",
)
CAE3 = CAEConfig(
    stages=(Stage(24, (5, 5), (2, 2)), Stage(48, (5, 4), (1, 2)), Stage(32, (4, 3), (2, 2))),
    out_kernel=(5, 5),
    name="cae3",
)


class CAE(nn.Module):
    """Conv/ReLU/MaxPool encoder, Conv/ReLU/UpSampling decoder, 1-filter sigmoid output.

    The decoder's stage ``j`` (counted from the innermost) has the filters and
    kernel of encoder stage ``j`` and undoes its pooling.  This is the paper's
    layout (Table 3): the decoder's first TConv keeps the innermost filter count.
    """

    def __init__(self, cfg: CAEConfig = CAE2):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        cin = 1
        for st in cfg.stages:
            layers += [conv_same(cin, st.filters, st.kernel), nn.ReLU()]
            if st.pool != (1, 1):
                layers.append(nn.MaxPool2d(st.pool, st.pool))
            cin = st.filters
        self.encoder = nn.Sequential(*layers)
        layers = []
        for st in reversed(cfg.stages):
            layers += [conv_same(cin, st.filters, st.kernel, transposed=True), nn.ReLU()]
            if st.pool != (1, 1):
                layers.append(nn.Upsample(scale_factor=tuple(float(p) for p in st.pool), mode="nearest"))
            cin = st.filters
        self.decoder = nn.Sequential(*layers)
        self.head = nn.Sequential(conv_same(cin, 1, cfg.out_kernel), nn.Sigmoid())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.decoder(self.encoder(x)))


def pooling_factor(cfg: CAEConfig) -> tuple[int, int]:
    fr, fc = 1, 1
    for st in cfg.stages:
        fr *= st.pool[0]
        fc *= st.pool[1]
    return fr, fc


def valid_for_window(cfg: CAEConfig, window: tuple[int, int] = WINDOW) -> bool:
    """True when the poolings divide the window exactly (so output shape == input shape)."""
    fr, fc = pooling_factor(cfg)
    return window[0] % fr == 0 and window[1] % fc == 0


class CAEFamily(Family):
    name = "cae"
    module_type = CAE
    config_type = CAEConfig


FAMILY = CAEFamily()
