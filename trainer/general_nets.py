"""The scene-general CAE ("cae-general"): one network for any exposure and any row period.

Input (N, 2, 256, 16) float32: plane 0 is a 256x16 window of the ROI resampled to the
canonical 5 rows per chip (``receiver.frontend.resample``) and z-scored; plane 1 is constant,
``log10(ESR)`` of the declared exposure (``ESR = t_exp / t_sym``).  Output (N, 1, 256, 1): the
sigmoid chip level at the start of each canonical row's exposure.

The body is the column-combining layout of ``trainer.nets.column`` (first convolution spans the 16
columns, then row-only Conv/ReLU/MaxPool 2x1 stages, mirrored Conv/ReLU/Upsample 2x1 decoder,
a sigmoid head with one output column).  The ESR conditions every hidden layer by FiLM: a
two-layer perceptron maps the constant plane's mean to a per-channel scale ``1 + g`` and shift
``b`` applied after each convolution (its last layer starts at zero, so an untrained network
ignores the ESR).  With ``conditioned=False`` the network ignores plane 1 (a blind network,
kept for the comparison in docs/training.md).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from .nets.base import conv_same


def _rows_conv(cin: int, cout: int, k: int, cols: int = 1, transposed: bool = False) -> nn.Sequential:
    """'same' along the rows, 'valid' across ``cols`` columns (was trainer.nets1d._rows_conv before main's
    trainer/nets/ registry; the same modules, so the shipped state dict loads unchanged)."""
    return conv_same(cin, cout, (k, cols), transposed, valid_columns=True)

WINDOW = (256, 16)
PLANES = 2  # z-scored window, constant log10(ESR)


@dataclass(frozen=True)
class GeneralConfig:
    filters: tuple[int, ...] = (16, 32, 32, 32)
    kernels: tuple[int, ...] = (9, 7, 5, 5)
    out_kernel: int = 5
    film_hidden: int = 16
    conditioned: bool = True
    name: str = "cae-general"

    def __post_init__(self) -> None:
        if len(self.filters) != len(self.kernels) or not self.filters:
            raise ValueError("filters and kernels need one entry per stage")
        if WINDOW[0] % (2 ** len(self.filters)):
            raise ValueError(f"{len(self.filters)} 2x1 poolings do not divide {WINDOW[0]} rows")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["filters"], d["kernels"] = list(self.filters), list(self.kernels)
        return d

    @staticmethod
    def from_dict(d: dict) -> "GeneralConfig":
        return GeneralConfig(tuple(int(f) for f in d["filters"]), tuple(int(k) for k in d["kernels"]),
                             int(d["out_kernel"]), int(d.get("film_hidden", 16)), bool(d.get("conditioned", True)),
                             d.get("name", "cae-general"))


class GeneralCAE(nn.Module):
    input_planes = PLANES  # what trainer.export feeds the graph

    def __init__(self, cfg: GeneralConfig = GeneralConfig()):
        super().__init__()
        self.cfg = cfg
        self.enc = nn.ModuleList()
        cin, width = 1, WINDOW[1]
        for f, k in zip(cfg.filters, cfg.kernels):
            self.enc.append(_rows_conv(cin, f, k, width))
            cin, width = f, 1
        self.dec = nn.ModuleList()
        for f, k in zip(reversed(cfg.filters), reversed(cfg.kernels)):
            self.dec.append(_rows_conv(cin, f, k, transposed=True))
            cin = f
        self.head = _rows_conv(cin, 1, cfg.out_kernel)
        self.channels = list(cfg.filters) + list(reversed(cfg.filters))
        self.pool = nn.MaxPool2d((2, 1), (2, 1))
        self.up = nn.Upsample(scale_factor=(2.0, 1.0), mode="nearest")
        if cfg.conditioned:
            self.film = nn.Sequential(nn.Linear(1, cfg.film_hidden), nn.ReLU(),
                                      nn.Linear(cfg.film_hidden, 2 * sum(self.channels)))
            nn.init.zeros_(self.film[2].weight)
            nn.init.zeros_(self.film[2].bias)
        else:
            self.film = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x[:, :1]
        mods: list[tuple[torch.Tensor, torch.Tensor]] = []
        if self.film is not None:
            c = x[:, 1:2].mean(dim=(2, 3))  # (N, 1): log10(ESR)
            p = self.film(c)
            o = 0
            for ch in self.channels:
                g = p[:, o : o + ch, None, None]
                b = p[:, o + ch : o + 2 * ch, None, None]
                mods.append((g, b))
                o += 2 * ch
        i = 0
        for conv in self.enc:
            h = conv(h)
            if mods:
                g, b = mods[i]
                h = h * (1.0 + g) + b
            h = self.pool(torch.relu(h))
            i += 1
        for conv in self.dec:
            h = conv(h)
            if mods:
                g, b = mods[i]
                h = h * (1.0 + g) + b
            h = self.up(torch.relu(h))
            i += 1
        return torch.sigmoid(self.head(h))


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def macs_per_window(cfg: GeneralConfig) -> int:
    """Multiply-accumulates of one window through the convolutions and the FiLM perceptron."""
    macs, cin, r, width = 0, 1, WINDOW[0], WINDOW[1]
    for f, k in zip(cfg.filters, cfg.kernels):
        macs += r * f * cin * k * width
        cin, width, r = f, 1, r // 2
    for f, k in zip(reversed(cfg.filters), reversed(cfg.kernels)):
        macs += r * f * cin * k
        cin, r = f, r * 2
    film = cfg.film_hidden * (1 + 4 * sum(cfg.filters)) if cfg.conditioned else 0
    return macs + r * cin * cfg.out_kernel + film


LAYOUT = ("input plane 0: Conv (k x 16, valid across columns), then row-only Conv/ReLU/MaxPool 2x1 encoder, "
          "Conv/ReLU/Upsample 2x1 decoder, 1-column sigmoid head; plane 1 (log10 ESR) drives a FiLM scale and "
          "shift after every hidden convolution")
