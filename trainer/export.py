"""Export a trained model to ONNX with its facts in the metadata, plus a JSON model card.

The ONNX graph takes ``input`` (N, 1, 256, 16) float32, z-scored per window,
and gives ``output`` of the same shape (or (N, 1, 256, 1) for a one-column
head): sigmoid chip levels.  The batch axis is dynamic.  The MLP baseline takes
``input`` (N, 1, L) (one z-scored column, any L) and gives ``output`` (N, 1, L).
``metadata_props`` carry the scene and training facts that
``receiver.equalizers.models`` reads back (all values are strings; ``card``
holds the whole card as JSON).  The card format is in docs/spec.md.

    python -m trainer.export build/train/cae2_444us.pt models/cae2_444us.onnx
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import warnings
from pathlib import Path

import onnx
import torch
from onnx import numpy_helper
from torch import nn

from . import check, checkpoint, nets
from .config import TrainResult, machine_description

OPSET = 17
FORMAT_VERSION = "occ-rx-model/1"


def export_onnx(model: nn.Module, path: str | Path, metadata: dict[str, object]) -> Path:
    """Write ``model`` to ``path`` (opset 17, dynamic batch) with ``metadata`` as metadata_props."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.cpu().eval()
    net, example, axes = nets.family_of(model).export_graph(model)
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


def make_card(res: TrainResult, version: str | None = None, reproduce: str = "", extra: dict | None = None) -> dict:
    """The model card of a result (docs/spec.md, "Model cards").

    The network's fields come from its family (``nets.Family.card_fields``); fields a
    family adds follow ``params``.  The edge augmentation is recorded when it was on.
    """
    cfg = res.config
    model = res.model
    fields = nets.family_of(model).card_fields(model)
    if version is None:
        version = _dt.date.today().isoformat()
    train_losses = [h["train_loss"] for h in res.history if h.get("train_loss") is not None]
    data_fields: dict = {"generator": "trainer.generator (paper Section 4.1)", "pairs": cfg.pairs}
    edge = cfg.edge()
    if edge is not None:
        data_fields["edge_augmentation"] = {"fraction": edge, "max_dark_rows": cfg.edge_rows}
    own = {k: v for k, v in fields.items() if k not in ("architecture", "input", "output")}
    card = {
        "format": FORMAT_VERSION,
        "name": f"{nets.topology_of(model)}_{cfg.exposure_us:g}us",
        "topology": nets.topology_of(model),
        "architecture": fields["architecture"],
        "params": nets.count_params(model),
        **own,
        "version": version,
        "scene": {
            "exposure_us": cfg.exposure_us,
            "row_period_us": cfg.row_period_us,
            "symbol_us": cfg.symbol_us,
            "esr": round(cfg.exposure_us / cfg.symbol_us, 4),
            "window": list(nets.WINDOW),
        },
        "input": fields["input"],
        "output": fields["output"],
        "data": data_fields | {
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
            "machine": machine_description(),
            "threads": cfg.threads or torch.get_num_threads(),
        },
        "train_loss": train_losses[-1] if train_losses else None,
        "val_loss": res.best_val,
        "reproduce": reproduce,
    }
    if extra:
        card.update(extra)
    return card


def write_card(card: dict, path: Path) -> None:
    path.write_text(json.dumps(card, indent=2, sort_keys=False) + "\n")


def export_trained(res: TrainResult, out: str | Path, version: str | None = None, reproduce: str = "",
                   extra: dict | None = None, check_chips: bool = False, threads: int = 1) -> dict:
    """Export ``res`` to ``out`` (ONNX) and its card beside it (.json); returns the card.

    With ``check_chips``, the exported model's hard chip decisions are measured on fresh
    windows of its exposure at 30 dB (``trainer.check``, the shipped-model bar) and the
    figure goes into the card and the ONNX metadata.
    """
    out = Path(out)
    card = make_card(res, version, reproduce, extra)
    export_onnx(res.model, out, metadata_from_card(card))
    if check_chips:
        card["chip_check"] = check.chip_check(out, threads=threads)
        export_onnx(res.model, out, metadata_from_card(card))  # the embedded card carries it too
    write_card(card, out.with_suffix(".json"))
    return card


def load_onnx_weights(path: str | Path) -> nn.Module:
    """A torch model holding the weights of an ONNX file exported here (its card gives topology and layout)."""
    proto = onnx.load(str(path))
    meta = {p.key: p.value for p in proto.metadata_props}
    card = json.loads(meta.get("card", "{}"))
    arch = card.get("architecture")
    if not arch or card.get("topology") not in nets.TOPOLOGIES:
        raise ValueError(f"{path}: no architecture of a known topology in its card; not exported by trainer.export")
    model = nets.build(card["topology"], arch)
    return load_weights_into(model, proto, path)


def load_weights_into(model: nn.Module, proto, path: str | Path = "model") -> nn.Module:
    """``model`` with the weights of the ONNX graph ``proto`` that this trainer exported from a network of
    the same layout (its family maps the graph's names; tensors the exporter aliased are followed)."""
    tensors = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in proto.graph.initializer}
    for node in proto.graph.node:  # the exporter stores equal tensors once and aliases the rest
        if node.op_type == "Identity" and node.input[0] in tensors:
            tensors[node.output[0]] = tensors[node.input[0]]
        if node.op_type == "GRU":  # its fused weights, by their role (the family maps them to its own names)
            for role, name in zip("WRB", node.input[1:4]):
                if name in tensors:
                    tensors[f"GRU:{role}"] = tensors[name]
    want = model.state_dict()
    state = nets.family_of(model).weights_from_onnx(tensors, list(want))
    misfit = [n for n in want if n not in state or tuple(state[n].shape) != tuple(want[n].shape)]
    if misfit:
        raise ValueError(f"{path}: not of this layout: {len(misfit)} weights not found in the ONNX graph or of "
                         f"another shape ({misfit[:3]} ...)")
    model.load_state_dict(state)
    return model


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.export",
                                description="Export a training checkpoint to ONNX + JSON card.")
    p.add_argument("checkpoint")
    p.add_argument("out")
    p.add_argument("--version", default=None)
    a = p.parse_args(argv)
    res = checkpoint.result_of(a.checkpoint)
    card = export_trained(res, a.out, a.version, reproduce=f"python -m trainer.export {a.checkpoint} {a.out}")
    print(f"wrote {a.out} (val mse {card['val_loss']:.5f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
