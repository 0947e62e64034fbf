"""The paper's convolutional autoencoders (SPEC section 4) and the MLP baseline.

Every layer is stride 1 with Keras-style "same" padding: an even kernel ``k``
pads ``(k - 1) // 2`` before and ``k // 2`` after (Keras ``Conv2D``).  A
stride-1 "same" transposed convolution is a convolution with a flipped kernel,
so the decoder's "TConv" layers are written as ``Conv2d`` with the padding of a
Keras ``Conv2DTranspose`` (``k // 2`` before, ``(k - 1) // 2`` after); the
parameter counts are identical and the ONNX graph stays a plain Conv.

Input: (N, 1, 256, 16), z-scored per window.  Output: same shape, sigmoid chip
levels (the training-target convention of ``trainer.generator``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

WINDOW = (256, 16)


def _same_pad(kernel: tuple[int, int], transposed: bool = False) -> nn.ZeroPad2d:
    kh, kw = kernel
    if transposed:
        top, bottom, left, right = kh // 2, (kh - 1) // 2, kw // 2, (kw - 1) // 2
    else:
        top, bottom, left, right = (kh - 1) // 2, kh // 2, (kw - 1) // 2, kw // 2
    return nn.ZeroPad2d((left, right, top, bottom))


def conv_same(cin: int, cout: int, kernel: tuple[int, int], transposed: bool = False) -> nn.Sequential:
    """A stride-1 'same' convolution (or stride-1 'same' transposed convolution)."""
    return nn.Sequential(_same_pad(kernel, transposed), nn.Conv2d(cin, cout, kernel))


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
        stages = tuple(Stage(int(s["filters"]), tuple(s["kernel"]), tuple(s["pool"])) for s in d["stages"])
        return CAEConfig(stages=stages, out_kernel=tuple(d["out_kernel"]), name=d.get("name", "cae"))


# SPEC section 4, the reading of the paper's Table 3 that gives its parameter counts.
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
TOPOLOGIES = {"cae2": CAE2, "cae3": CAE3}
EXPECTED_PARAMS = {"cae2": 79_185, "cae3": 114_689}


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


class MLPEqualizer(nn.Module):
    """Younus et al.'s 1-D MLP: ``taps`` pixels along a column -> ``hidden`` (ReLU) -> 1 (sigmoid).

    It slides one row at a time down a column, so it is written as a 1-D
    convolution (``Conv1d(1, hidden, taps)`` then a 1x1 ``Conv1d(hidden, 1)``):
    mathematically the same dense network evaluated at every row, but one call
    for the whole column.  Input (N, 1, L) with L >= taps (one z-scored column,
    or the column mean of a window); output (N, 1, L - taps + 1): the chip level
    at the row ``taps // 2`` rows below each window's first row ('valid' mode,
    centred).  Odd ``taps`` are not required; the default 500 is the paper's.
    """

    def __init__(self, taps: int = 500, hidden: int = 200):
        super().__init__()
        self.taps = taps
        self.hidden_units = hidden
        self.hidden = nn.Conv1d(1, hidden, taps)
        self.out = nn.Conv1d(hidden, 1, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.out(torch.relu(self.hidden(x))))


def build(topology: str | CAEConfig) -> nn.Module:
    if isinstance(topology, CAEConfig):
        return CAE(topology)
    if topology in TOPOLOGIES:
        return CAE(TOPOLOGIES[topology])
    if topology == "mlp":
        return MLPEqualizer()
    raise ValueError(f"unknown topology {topology!r}; known: {sorted(TOPOLOGIES) + ['mlp']}")


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
