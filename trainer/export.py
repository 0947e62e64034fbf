"""Export a trained model to ONNX with its facts in the metadata, plus a JSON model card.

The ONNX graph takes ``input`` (N, 1, 256, 16) float32, z-scored per window,
and gives ``output`` of the same shape: sigmoid chip levels.  The batch axis is
dynamic.  The MLP baseline takes ``input`` (N, 1, L) (one z-scored column, any
L) and gives ``output`` (N, 1, L).  ``metadata_props`` carry the scene and
training facts that ``receiver.equalizers.models`` reads back (all values are strings;
``card`` holds the whole card as JSON).

    python -m trainer.export build/train/cae2_444us.pt models/cae2_444us.onnx
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import warnings
from pathlib import Path

import torch
from torch import nn

from . import nets

OPSET = 17
FORMAT_VERSION = "occ-rx-model/1"


class _MLPColumn(nn.Module):
    """The MLP as exported: (N, 1, L) -> (N, 1, L), zero-padded so every row gets a value."""

    def __init__(self, mlp: nets.MLPEqualizer):
        super().__init__()
        self.mlp = mlp

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        t = self.mlp.taps
        return self.mlp(nn.functional.pad(x, ((t - 1) // 2, t // 2)))


def model_topology(model: nn.Module) -> str:
    if isinstance(model, nets.MLPEqualizer):
        return "mlp"
    return model.cfg.name


def export_onnx(model: nn.Module, path: str | Path, metadata: dict[str, object]) -> Path:
    """Write ``model`` to ``path`` (opset 17, dynamic batch) with ``metadata`` as metadata_props."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.cpu().eval()
    if isinstance(model, nets.MLPEqualizer):
        net: nn.Module = _MLPColumn(model).eval()
        example = torch.zeros(2, 1, 256)
        axes = {"input": {0: "batch", 2: "rows"}, "output": {0: "batch", 2: "rows"}}
    else:
        net = model
        example = torch.zeros(2, getattr(model, "input_planes", 1), *nets.WINDOW)
        axes = {"input": {0: "batch"}, "output": {0: "batch"}}
    tmp = path.with_suffix(".tmp.onnx")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (example,), str(tmp), input_names=["input"], output_names=["output"],
                          dynamic_axes=axes, opset_version=OPSET, dynamo=False)
    proto = onnx.load(str(tmp))
    tmp.unlink()
    proto.producer_name = "occ-rx trainer"
    del proto.metadata_props[:]
    for k, v in metadata.items():
        entry = proto.metadata_props.add()
        entry.key = str(k)
        entry.value = v if isinstance(v, str) else json.dumps(v)
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path


def metadata_from_card(card: dict) -> dict[str, object]:
    scene = card["scene"]
    return {
        "format": FORMAT_VERSION,
        "exposure_us": scene["exposure_us"],
        "row_period_us": scene["row_period_us"],
        "symbol_us": scene["symbol_us"],
        "esr": scene["esr"],
        "topology": card["topology"],
        "train_snr_db": card["data"]["snr_db"],
        "snr_domain": card["data"]["snr_domain"],
        "val_loss": card["val_loss"],
        "params": card["params"],
        "version": card["version"],
        "input": card["input"],
        "card": json.dumps(card, sort_keys=True),
    }


def make_card(res, version: str | None = None, reproduce: str = "", extra: dict | None = None) -> dict:
    from . import train as _train

    cfg = res.config
    model = res.model
    topo = model_topology(model)
    if version is None:
        version = _dt.date.today().isoformat()
    train_losses = [h["train_loss"] for h in res.history if h.get("train_loss") is not None]
    card = {
        "format": FORMAT_VERSION,
        "name": f"{topo}_{cfg.exposure_us:g}us",
        "topology": topo,
        "architecture": model.cfg.to_dict() if hasattr(model, "cfg") else
        {"taps": model.taps, "hidden": model.hidden_units},
        "params": nets.count_params(model),
        "version": version,
        "scene": {
            "exposure_us": cfg.exposure_us,
            "row_period_us": cfg.row_period_us,
            "symbol_us": cfg.symbol_us,
            "esr": round(cfg.exposure_us / cfg.symbol_us, 4),
            "window": list(nets.WINDOW),
        },
        "input": ("(N,1,L) float32: one column, z-scored per window" if topo == "mlp"
                  else "(N,1,256,16) float32, z-scored per window (mean 0, std 1)"),
        "output": "same shape as input: sigmoid chip level at the start of each row's exposure",
        "data": {
            "generator": "trainer.generator (paper Section 4.1)",
            "pairs": cfg.pairs,
            "val_fraction": cfg.val_fraction,
            "snr_db": list(cfg.snr_db),
            "snr_domain": cfg.snr_domain,
            "seed": cfg.seed,
        },
        "training": {
            "optimizer": "Adam",
            "lr": cfg.lr,
            "batch_size": cfg.batch_size,
            "loss": "MSE + L1/L2 weight penalty",
            "l1": cfg.l1,
            "l2": cfg.l2,
            "epochs_run": sum(1 for h in res.history if h["epoch"] >= 0),
            "max_epochs": cfg.epochs,
            "best_epoch": res.best_epoch + 1,
            "stopped": res.stopped,
            "patience": cfg.patience,
            "init_from": cfg.init_from,
            "history": res.history,
            "seconds": round(res.seconds, 1),
            "machine": _train.machine_description(),
            "threads": cfg.threads or torch.get_num_threads(),
        },
        "train_loss": train_losses[-1] if train_losses else None,
        "val_loss": res.best_val,
        "reproduce": reproduce,
    }
    if extra:
        card.update(extra)
    return card


def export_trained(res, out: str | Path, version: str | None = None, reproduce: str = "",
                   extra: dict | None = None) -> dict:
    """Export a :class:`trainer.train.TrainResult` to ``out`` and its card to ``out`` with .json."""
    out = Path(out)
    card = make_card(res, version, reproduce, extra)
    export_onnx(res.model, out, metadata_from_card(card))
    write_card(card, out.with_suffix(".json"))
    return card


def write_card(card: dict, path: Path) -> None:
    path.write_text(json.dumps(card, indent=2, sort_keys=False) + "\n")


def result_from_checkpoint(ckpt: str | Path):
    """A TrainResult rebuilt from a checkpoint (best weights), for exporting an interrupted run."""
    from . import train as _train

    st = torch.load(ckpt, map_location="cpu", weights_only=False)
    c = dict(st["config"])
    c["snr_db"] = tuple(c["snr_db"])
    cfg = _train.TrainConfig(**c)
    model = _train.build_model(cfg, st["arch"])
    model.load_state_dict(st["best_state"] or st["model"])
    model.eval()
    return _train.TrainResult(model, st["history"], st["best_val"], st["best_epoch"],
                              len(st["history"]), st["seconds"], "exported from checkpoint", cfg)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.export",
                                description="Export a training checkpoint to ONNX + JSON card.")
    p.add_argument("checkpoint")
    p.add_argument("out")
    p.add_argument("--version", default=None)
    a = p.parse_args(argv)
    res = result_from_checkpoint(a.checkpoint)
    card = export_trained(res, a.out, a.version, reproduce=f"python -m trainer.export {a.checkpoint} {a.out}")
    print(f"wrote {a.out} (val mse {card['val_loss']:.5f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
