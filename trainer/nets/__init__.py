"""The networks occ-train can train, in one registry (``TOPOLOGIES``).

A *topology* is a name (``--topology`` of occ-train, ``topology`` of a model
card) bound to a *family* (``base.Family``: one kind of network and everything
the trainer needs to know about it) and the family's config for that name.
The families are ``cae`` (the paper's 2-D CAEs), ``column`` (the
column-combining cae1d and cae1d-lite) and ``mlp`` (Younus et al.'s baseline);
``base`` holds what they share (the 256x16 window, Keras 'same' padding, the
parameter count).

Everything above this package asks the registry and never the network's type
or its architecture's keys: occ-train's choices and default edge augmentation,
checkpoints, card fields, the ONNX export and reading its weights back, the
loss's (output, target) pair, the MLP's tall training windows.

**Adding a topology** is a change in this package only:

- a new layout of an existing family: one ``Topology(...)`` line in
  ``TOPOLOGIES`` below, with its config;
- a new kind of network: a module beside ``cae.py`` with its config (a frozen
  dataclass with ``name``, ``to_dict()`` and ``from_dict()``), its
  ``nn.Module`` (built from the config, kept as ``self.cfg``) and a
  ``Family`` subclass overriding only what differs from a (N,1,256,16) ->
  (N,1,256,16) network; add its ``FAMILY`` to ``FAMILIES`` and its topologies
  to ``TOPOLOGIES``.

The receiver learns of a new topology from the model's metadata
(``receiver.equalizers.models``); ``tests/trainer/test_nets.py`` builds,
exports and reloads every registered topology.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from torch import nn

from . import cae, column, general, mlp
from .base import WINDOW, Family, conv_same, count_params, same_padding

__all__ = ["WINDOW", "Family", "Topology", "TOPOLOGIES", "FAMILIES", "build", "from_config", "family_of",
           "topology_of", "conv_same", "count_params", "same_padding", "cae", "column", "general", "mlp"]


@dataclass(frozen=True)
class Topology:
    name: str
    family: Family
    config: Any
    edge_fraction: float | None = None  # occ-train's default share of edge windows (None: no augmentation)
    params: int | None = None  # the parameter count the network must have (the paper's, for its CAEs)


FAMILIES: tuple[Family, ...] = (cae.FAMILY, column.FAMILY, general.FAMILY, mlp.FAMILY)

TOPOLOGIES: dict[str, Topology] = {t.name: t for t in (
    Topology("cae2", cae.FAMILY, cae.CAE2, params=79_185),
    Topology("cae3", cae.FAMILY, cae.CAE3, params=114_689),
    Topology("cae1d", column.FAMILY, column.CAE1D, edge_fraction=0.3),
    Topology("cae1d-lite", column.FAMILY, column.CAE1D_LITE, edge_fraction=0.3),
    Topology("mlp", mlp.FAMILY, mlp.MLPConfig()),
    # the scene-general CAE (issue 12): trained by python -m trainer.general, not occ-train
    Topology("cae-general", general.FAMILY, general.GeneralConfig()),
)}


def topology(name: str) -> Topology:
    try:
        return TOPOLOGIES[name]
    except KeyError:
        raise ValueError(f"unknown topology {name!r}; known: {sorted(TOPOLOGIES)}") from None


def build(name: str, arch: dict | None = None) -> nn.Module:
    """The untrained network of topology ``name``; ``arch`` (a card's or checkpoint's architecture) overrides
    its layout within the family."""
    t = topology(name)
    return t.family.build(t.config if arch is None else t.family.config_from_dict(arch))


def from_config(cfg: Any) -> nn.Module:
    """The untrained network of any family's config (e.g. a layout drawn by the hyperparameter search)."""
    for fam in FAMILIES:
        if isinstance(cfg, fam.config_type):
            return fam.build(cfg)
    raise ValueError(f"no family takes a {type(cfg).__name__}")


def family_of(model: nn.Module) -> Family:
    for fam in FAMILIES:
        if isinstance(model, fam.module_type):
            return fam
    raise ValueError(f"{type(model).__name__} is not a network of trainer.nets")


def topology_of(model: nn.Module) -> str:
    """The topology name a model's card carries (its config's ``name``)."""
    family_of(model)
    return str(model.cfg.name)
