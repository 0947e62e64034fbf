"""What every network of occ-train shares: the window, Keras 'same' padding, and the ``Family`` interface.

A *family* is one kind of network (the paper's 2-D CAE, the column-combining
CAE, the MLP) and says everything the rest of the trainer needs to know about
it: how to build it from its config, how its config reads and writes a card's
``architecture``, what its card says, what the loss compares, what training
pairs it needs and what graph is exported.  The defaults below are those of a
network that maps (N, 1, 256, 16) z-scored windows to chip levels of the same
shape, so a new family overrides only what differs.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch
from torch import nn

from .. import data
from ..generator import GeneratorConfig

WINDOW = (256, 16)  # rows x columns of the receiver's windows (the shipped-model contract)

INPUT_DOC = "(N,1,256,16) float32, z-scored per window (mean 0, std 1)"
OUTPUT_DOC = "same shape as input: sigmoid chip level at the start of each row's exposure"


def same_padding(k: int, transposed: bool = False) -> tuple[int, int]:
    """(before, after) padding of a stride-1 'same' layer of kernel ``k``, as Keras pads.

    An even ``Conv2D`` kernel pads ``(k - 1) // 2`` before and ``k // 2`` after; a stride-1
    ``Conv2DTranspose`` is a convolution with a flipped kernel, padded ``k // 2`` before and
    ``(k - 1) // 2`` after.  The decoders' "TConv" layers are written as ``Conv2d`` with that
    padding: identical parameter counts, and the ONNX graph stays a plain Conv.
    """
    return (k // 2, (k - 1) // 2) if transposed else ((k - 1) // 2, k // 2)


def conv_same(cin: int, cout: int, kernel: tuple[int, int], transposed: bool = False,
              valid_columns: bool = False) -> nn.Sequential:
    """A stride-1 'same' convolution (or 'same' transposed convolution) of ``kernel`` (rows x columns).

    ``valid_columns``: 'same' along the rows only, 'valid' across the columns (a kernel that
    spans every column leaves one).
    """
    top, bottom = same_padding(kernel[0], transposed)
    left, right = (0, 0) if valid_columns else same_padding(kernel[1], transposed)
    return nn.Sequential(nn.ZeroPad2d((left, right, top, bottom)), nn.Conv2d(cin, cout, kernel))


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


class Family:
    """One kind of network; subclasses set the class attributes and override what differs."""

    name: ClassVar[str] = ""
    module_type: ClassVar[type[nn.Module]] = nn.Module
    config_type: ClassVar[type] = object
    same_rows: ClassVar[bool] = True  # inputs and targets have the same rows (edge augmentation applies)
    onnx_prefix: ClassVar[str] = ""  # prefix of the weights' names in the exported graph

    def weights_from_onnx(self, tensors: dict[str, torch.Tensor], names: list[str]) -> dict[str, torch.Tensor]:
        """The state dict (``names``) from the exported graph's tensors (initializers and their aliases);
        missing names are left out, for the caller to report."""
        return {n: tensors[self.onnx_prefix + n] for n in names if self.onnx_prefix + n in tensors}

    def build(self, cfg: Any) -> nn.Module:
        return self.module_type(cfg)

    def config_from_dict(self, d: dict) -> Any:
        return self.config_type.from_dict(d)  # type: ignore[attr-defined]

    def card_fields(self, model: nn.Module) -> dict:
        """The card's fields that depend on the network: architecture, input and output; a family may add
        its own (they follow ``params`` in the card)."""
        return {"architecture": model.cfg.to_dict(), "input": INPUT_DOC, "output": OUTPUT_DOC}

    def predict(self, model: nn.Module, x: torch.Tensor) -> torch.Tensor:
        """The model's output in the target's shape (N, 1, rows, cols)."""
        return model(x)

    def loss_pair(self, model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What the loss compares: (output, target)."""
        return self.predict(model, x), y

    def make_split(self, model: nn.Module, gcfg: GeneratorConfig, pairs: int, val_fraction: float,
                   seed: int) -> data.Split:
        """The training and validation pairs this network learns from."""
        return data.make_split(gcfg, pairs, val_fraction, seed)

    def export_graph(self, model: nn.Module) -> tuple[nn.Module, torch.Tensor, dict]:
        """(module to export, example input, dynamic axes) of the ONNX graph."""
        return model, torch.zeros(2, 1, *WINDOW), {"input": {0: "batch"}, "output": {0: "batch"}}
