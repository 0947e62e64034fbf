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
from torch.nn import functional as F

from .base import WINDOW, Family, conv_same, count_params

PLANES = 2  # z-scored window, constant log10(ESR)


def _rows_conv(cin: int, cout: int, k: int, cols: int = 1, transposed: bool = False) -> nn.Sequential:
    """'same' along the rows, 'valid' across ``cols`` columns (the column family's convolution)."""
    return conv_same(cin, cout, (k, cols), transposed=transposed, valid_columns=True)


@dataclass(frozen=True)
class GeneralConfig:
    filters: tuple[int, ...] = (16, 32, 32, 32)
    kernels: tuple[int, ...] = (9, 7, 5, 5)
    out_kernel: int = 5
    film_hidden: int = 16
    conditioned: bool = True
    name: str = "cae-general"
    # the chain block (empty: none): residual branches at the full canonical resolution, each two 3-tap row
    # convolutions dilated by one of these many canonical rows (10 = one bit at 5 rows a chip), so that bits
    # whole bits apart meet in one layer: at an exposure of k whole bits the rows carry only b[n] - b[n+k]
    # (receiver.phy.exposure.manchester_null) and the equalizer must follow those chains
    chain_dilations: tuple[int, ...] = ()
    chain_width: int = 16
    # the recurrent block (0: none): a bidirectional GRU of this many units a direction along the rows of the
    # encoder's output (the bottleneck, 256 / 2**stages rows), added back through a 1x1 convolution that starts
    # at zero.  A recurrence carries a decision along the whole window, as a Viterbi detector's state does,
    # where convolutions reach only their receptive field: at a null the chain of bit differences
    # b[n] - b[n+k] may be resolved many bits away
    recurrent: int = 0

    def __post_init__(self) -> None:
        if len(self.filters) != len(self.kernels) or not self.filters:
            raise ValueError("filters and kernels need one entry per stage")
        if WINDOW[0] % (2 ** len(self.filters)):
            raise ValueError(f"{len(self.filters)} 2x1 poolings do not divide {WINDOW[0]} rows")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["filters"], d["kernels"] = list(self.filters), list(self.kernels)
        if self.chain_dilations:
            d["chain_dilations"] = list(self.chain_dilations)
        else:  # no chain block: the dict of the layouts written before it existed
            del d["chain_dilations"], d["chain_width"]
        if not self.recurrent:
            del d["recurrent"]
        return d

    @staticmethod
    def from_dict(d: dict) -> "GeneralConfig":
        return GeneralConfig(tuple(int(f) for f in d["filters"]), tuple(int(k) for k in d["kernels"]),
                             int(d["out_kernel"]), int(d.get("film_hidden", 16)), bool(d.get("conditioned", True)),
                             d.get("name", "cae-general"), tuple(int(x) for x in d.get("chain_dilations", ())),
                             int(d.get("chain_width", 16)), int(d.get("recurrent", 0)))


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
        self.chain = nn.ModuleList()
        c0 = cfg.filters[0]
        for d in cfg.chain_dilations:
            inner = nn.Conv2d(c0, cfg.chain_width, (3, 1), dilation=(d, 1), padding=(d, 0))
            outer = nn.Conv2d(cfg.chain_width, c0, (3, 1), dilation=(d, 1), padding=(d, 0))
            nn.init.zeros_(outer.weight)  # a new branch starts as the identity: warm starts keep their function
            nn.init.zeros_(outer.bias)
            self.chain.append(nn.Sequential(inner, nn.ReLU(), outer))
        if cfg.recurrent:
            self.rnn = nn.GRU(cfg.filters[-1], cfg.recurrent, bidirectional=True)
            self.rnn_out = nn.Conv2d(2 * cfg.recurrent, cfg.filters[-1], 1)  # a 1x1 convolution: the export keeps its name
            nn.init.zeros_(self.rnn_out.weight)  # starts as the identity: a warm start keeps its function
            nn.init.zeros_(self.rnn_out.bias)
        else:
            self.rnn = None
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
        return self.run(x)

    def run(self, x: torch.Tensor, side_by_side: bool = False,
            first_weight: torch.Tensor | None = None) -> torch.Tensor:
        """(N, 2, 256, 16) -> (N, 1, 256, 1).  ``side_by_side``: the N windows lie next to each other along
        the width, (1, C, 256, N), so that every convolution is one call over all of them (the exported
        graph's layout, :class:`SideBySide`); the function is the same.  There the 16 columns are the
        first convolution's input channels: its (k x 16) kernel, 'valid' across the columns, is the
        same sum as a (k x 1) kernel over 16 channels."""
        rows, cols = WINDOW
        p = self.film(x[:, 1:2].mean(dim=(2, 3))) if self.film is not None else None  # (N, 1): log10(ESR)
        if side_by_side:  # (N, 1, 256, 16) -> (1, 16, 256, N) by 2D transposes, every shape a constant:
            # onnxruntime runs those several times faster than the one 4D permutation that says the same
            h = x[:, :1].reshape(-1, rows, cols).transpose(1, 2).reshape(-1, rows * cols).t().reshape(1, cols, rows, -1)
        else:
            h = x[:, :1]
        convs = list(self.enc) + list(self.dec)
        o = 0
        for i, conv in enumerate(convs):
            if side_by_side and i == 0:
                pad, c = conv[0], conv[1]
                w = c.weight.permute(0, 3, 2, 1) if first_weight is None else first_weight  # (f, 1, k, 16) -> (f, 16, k, 1)
                h = F.conv2d(pad(h), w, c.bias)
            else:
                h = conv(h)
            if p is not None:
                ch = self.channels[i]
                g, b = p[:, o : o + ch], p[:, o + ch : o + 2 * ch]
                o += 2 * ch
                if side_by_side:  # (N, ch) -> (1, ch, 1, N)
                    g, b = g.transpose(0, 1).reshape(1, ch, 1, -1), b.transpose(0, 1).reshape(1, ch, 1, -1)
                else:
                    g, b = g[:, :, None, None], b[:, :, None, None]
                h = h * (1.0 + g) + b
            h = torch.relu(h)
            if i == 0 and len(self.chain):
                h = h + sum(branch(h) for branch in self.chain)
            h = self.pool(h) if i < len(self.enc) else self.up(h)  # encoder: 2x1 pooling; decoder: 2x1 upsampling
            if i == len(self.enc) - 1 and self.rnn is not None:
                h = h + self._recurrent(h, side_by_side)
        y = torch.sigmoid(self.head(h))
        if side_by_side:  # (1, 1, 256, N) -> (N, 1, 256, 1)
            return y.reshape(rows, -1).t().reshape(-1, 1, rows, 1)
        return y

    def _recurrent(self, h: torch.Tensor, side_by_side: bool) -> torch.Tensor:
        """The GRU along the rows of the bottleneck, for every window: (N, C, L, 1), or (1, C, L, N) side by
        side, in and out."""
        assert self.rnn is not None
        seq = h[0].permute(1, 2, 0) if side_by_side else h[..., 0].permute(2, 0, 1)  # (L, N, C)
        out = self.rnn(seq)[0]  # (L, N, 2 x units)
        out = out.permute(2, 0, 1).unsqueeze(0) if side_by_side else out.permute(1, 2, 0).unsqueeze(-1)
        return self.rnn_out(out)


class SideBySide(nn.Module):
    """What is exported: :meth:`GeneralCAE.run` with the windows side by side.  Same input and output as
    the network; onnxruntime runs each convolution as one call over a frame's windows instead of one
    per window, and the first one as a GEMM-friendly 16-channel convolution: 1.8-1.9x faster on this
    project's VM (``benchmarks/film_fold.py --against 61604d5``)."""

    def __init__(self, net: GeneralCAE):
        super().__init__()
        self.net = net
        # the first convolution's weights with the columns as channels, under a name of their own, so
        # that the exported file holds them as they are used (:meth:`GeneralFamily.weights_from_onnx` reads
        # them back)
        self.register_buffer("first_weight", net.enc[0][1].weight.detach().permute(0, 3, 2, 1).contiguous())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net.run(x, side_by_side=True, first_weight=self.first_weight)


def macs_per_window(cfg: GeneralConfig) -> int:
    """Multiply-accumulates of one window through the convolutions (the column family's layout, counted by
    ``column.macs_per_window``) and the FiLM perceptron."""
    from .column import macs_per_window as column_macs

    film = cfg.film_hidden * (1 + 4 * sum(cfg.filters)) if cfg.conditioned else 0
    chain = len(cfg.chain_dilations) * 2 * WINDOW[0] * 3 * cfg.filters[0] * cfg.chain_width
    h, c, steps = cfg.recurrent, cfg.filters[-1], WINDOW[0] // 2 ** len(cfg.filters)
    rnn = steps * (2 * 3 * h * (c + h) + 2 * h * c) if h else 0  # two directions, three gates; the 1x1 map back
    return column_macs(cfg) + film + chain + rnn  # type: ignore[arg-type]  # same filters / kernels / out_kernel fields


LAYOUT = ("input plane 0: Conv (k x 16, valid across columns), then row-only Conv/ReLU/MaxPool 2x1 encoder, "
          "Conv/ReLU/Upsample 2x1 decoder, 1-column sigmoid head; plane 1 (log10 ESR) drives a FiLM scale and "
          "shift after every hidden convolution")


def layout(cfg: GeneralConfig) -> str:
    """The card's description of ``cfg``'s layout."""
    out = LAYOUT
    if cfg.chain_dilations:
        out += (f"; after the first convolution, residual branches of two 3-tap row convolutions dilated by "
                f"{'/'.join(str(d) for d in cfg.chain_dilations)} canonical rows")
    if cfg.recurrent:
        out += (f"; at the bottleneck, a bidirectional GRU of {cfg.recurrent} units a direction along the rows, "
                "added back through a 1x1 convolution")
    return out


INPUT_DOC = ("(N,2,256,16) float32: plane 0 the ROI resampled to 5 rows per chip (receiver.frontend.resample), "
             "z-scored per window; plane 1 constant log10(ESR) of the declared exposure")
OUTPUT_DOC = "(N,1,256,1): sigmoid chip level at the start of each canonical row's exposure"


def _gru_weights(w: torch.Tensor, r: torch.Tensor, b: torch.Tensor, prefix: str) -> dict[str, torch.Tensor]:
    """torch's GRU parameters from an ONNX GRU's inputs: W (dirs, 3H, in), R (dirs, 3H, H), B (dirs, 6H), gate
    blocks in ONNX's order z, r, h, which torch orders r, z, n."""
    h = r.shape[-1]

    def torch_order(t: torch.Tensor) -> torch.Tensor:
        return torch.cat([t[h : 2 * h], t[:h], t[2 * h :]])

    out = {}
    for d, suffix in enumerate(("_l0", "_l0_reverse")[: w.shape[0]]):
        out[f"{prefix}weight_ih{suffix}"] = torch_order(w[d])
        out[f"{prefix}weight_hh{suffix}"] = torch_order(r[d])
        out[f"{prefix}bias_ih{suffix}"] = torch_order(b[d, : 3 * h])
        out[f"{prefix}bias_hh{suffix}"] = torch_order(b[d, 3 * h :])
    return out


class GeneralFamily(Family):
    """The registry's view of the scene-general CAE.  It is trained by ``python -m trainer.general`` on its own
    generator (``trainer.general_data``), not by occ-train's per-exposure splits."""

    name = "cae-general"
    module_type = GeneralCAE
    config_type = GeneralConfig

    def card_fields(self, model: nn.Module) -> dict:
        assert isinstance(model, GeneralCAE)
        return {"architecture": model.cfg.to_dict() | {"layout": layout(model.cfg)}, "input": INPUT_DOC, "output": OUTPUT_DOC,
                "macs_per_window": macs_per_window(model.cfg)}

    def loss_pair(self, model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return model(x), y[..., :1]

    def make_split(self, model, gcfg, pairs, val_fraction, seed):
        raise ValueError("cae-general is trained by python -m trainer.general (its own scene-general generator), "
                         "not by occ-train")

    onnx_prefix = "net."  # what SideBySide exports

    def weights_from_onnx(self, tensors: dict[str, torch.Tensor], names: list[str]) -> dict[str, torch.Tensor]:
        tensors = dict(tensors)
        if "first_weight" in tensors:  # SideBySide's copy of the first convolution's, columns as channels
            tensors[self.onnx_prefix + "enc.0.1.weight"] = tensors["first_weight"].permute(0, 3, 2, 1).contiguous()
        if "GRU:W" in tensors:  # the exporter fuses the GRU's weights into the ONNX GRU's W, R, B (gates z, r, h)
            tensors.update(_gru_weights(tensors["GRU:W"], tensors["GRU:R"], tensors["GRU:B"], self.onnx_prefix + "rnn."))
        found = super().weights_from_onnx(tensors, names)
        # a model exported before SideBySide (2026-12-21) names its weights as the network does
        return found if len(found) == len(names) else {n: tensors[n] for n in names if n in tensors}

    def export_graph(self, model: nn.Module) -> tuple[nn.Module, torch.Tensor, dict]:
        assert isinstance(model, GeneralCAE)
        return SideBySide(model).eval(), torch.zeros(2, PLANES, *WINDOW), {"input": {0: "batch"}, "output": {0: "batch"}}


FAMILY = GeneralFamily()
