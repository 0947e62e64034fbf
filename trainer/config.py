"""What a training run is asked to do (``TrainConfig``) and what it gives back (``TrainResult``).

The layer between the networks (``trainer.nets``) and everything that trains,
checkpoints, checks or exports them.
"""

from __future__ import annotations

import os
import platform
from dataclasses import dataclass, field

import torch
from torch import nn

from . import nets

DEFAULT_SNR_DB = (0.0, 40.0)


@dataclass
class TrainConfig:
    topology: str = "cae2"
    exposure_us: float = 444.0
    row_period_us: float = 18.904
    symbol_us: float = 94.5
    pairs: int = 35_500
    val_fraction: float = 0.1
    snr_db: tuple[float, float] = DEFAULT_SNR_DB
    snr_domain: str = "camera"
    epochs: int = 50
    batch_size: int = 32
    lr: float = 1e-3
    l1: float = 1e-8
    l2: float = 1e-7
    patience: int = 5
    min_delta: float = 0.0
    seed: int = 0
    threads: int = 0  # 0: torch's default
    device: str = "auto"
    init_from: str | None = None  # checkpoint (.pt) to fine-tune from
    max_minutes: float | None = None  # stop (after the epoch in progress) past this wall time
    progress: bool | str = True  # "force": a progress bar even when stderr is not a terminal
    edge_fraction: float | None = None  # share of edge windows (data.edge_augment); None: the topology's default
    edge_rows: int = 60  # at most this many dark rows at an edge window's top or bottom

    def edge(self) -> float | None:
        """The edge-augmentation share in force (None: no augmentation, plain MSE)."""
        if self.edge_fraction is not None:
            return self.edge_fraction
        t = nets.TOPOLOGIES.get(self.topology)
        return t.edge_fraction if t else None

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["snr_db"] = list(self.snr_db)
        return d

    @staticmethod
    def from_dict(d: dict) -> "TrainConfig":
        c = dict(d)
        c["snr_db"] = tuple(c["snr_db"])
        return TrainConfig(**c)


@dataclass
class TrainResult:
    model: nn.Module
    history: list[dict] = field(default_factory=list)
    best_val: float = float("inf")
    best_epoch: int = -1
    epochs_run: int = 0
    seconds: float = 0.0
    stopped: str = ""
    config: TrainConfig = field(default_factory=TrainConfig)


def machine_description() -> str:
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{platform.machine()} {platform.system()}, {os.cpu_count()} logical CPUs, {gpu}, torch {torch.__version__}"
