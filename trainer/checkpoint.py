"""occ-train's checkpoints: written after every epoch, read to resume, fine-tune or export an interrupted run.

A checkpoint (``torch.save``, format ``occ-train-checkpoint/1``) holds the run's
``TrainConfig``, the network's architecture (its config's ``to_dict``), the
current and the best weights, the optimiser, the history, the early-stopping
counters and the batch-order generator's state.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import nets
from .config import TrainConfig, TrainResult

FORMAT = "occ-train-checkpoint/1"


def save(path: Path, model: nn.Module, opt: torch.optim.Optimizer, cfg: TrainConfig, epoch: int,
         progress: dict[str, Any], rng_state: dict, seconds: float, finished: bool = False, stopped: str = "") -> None:
    """Write atomically; ``progress`` holds history, best_val, best_state, best_epoch and bad_epochs."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(
        {
            "format": FORMAT,
            "config": cfg.to_dict(),
            "arch": model.cfg.to_dict(),
            "epoch": epoch,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "history": progress["history"],
            "best_val": progress["best_val"],
            "best_state": progress["best_state"],
            "best_epoch": progress["best_epoch"],
            "bad_epochs": progress["bad_epochs"],
            "rng": rng_state,
            "seconds": seconds,
            "finished": finished,
            "stopped": stopped,
        },
        tmp,
    )
    os.replace(tmp, path)


def load(path: str | Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


def model_of(state: dict, topology: str, best: bool = False) -> nn.Module:
    """The network a checkpoint (or a fine-tuning source) holds: its architecture, its current weights (or,
    with ``best``, its best ones where it has them)."""
    model = nets.build(state.get("config", {}).get("topology", topology), state.get("arch"))
    model.load_state_dict((best and state.get("best_state")) or state["model"])
    return model


def result_of(path: str | Path) -> TrainResult:
    """A TrainResult rebuilt from a checkpoint (best weights), for exporting an interrupted run."""
    st = load(path)
    cfg = TrainConfig.from_dict(st["config"])
    model = model_of(st, cfg.topology, best=True).eval()
    return TrainResult(model, st["history"], st["best_val"], st["best_epoch"],
                       len(st["history"]), st["seconds"], "exported from checkpoint", cfg)
