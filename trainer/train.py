"""occ-train: train one CAE (or the MLP baseline) on the paper's synthetic data and export it.

Topologies: the paper's two- and three-stage CAEs (``trainer.nets``), the
column-combining cae1d (``trainer.nets1d``) and Younus et al.'s MLP.  Inputs are
z-scored per 256x16 window, the loss is MSE plus an L1+L2 weight penalty, the
optimiser Adam.  Noise is drawn per window, uniformly over an SNR range (camera
domain by default, SPEC section 1), so one model serves good and harsh light.
Optional edge augmentation (``--edge-fraction``, on by default for cae1d) adds
windows that cross a source's edge and masks the loss on their dark rows; the
validation set gets a fixed draw of the same.  Early stopping restores the best
validation weights.  A checkpoint is written after every epoch; ``--resume``
continues from it.  The export writes the ONNX model and its JSON card and
checks the model's hard chip decisions at 30 dB (``trainer.make_models``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from . import data, nets, nets1d

DEFAULT_SNR_DB = (0.0, 40.0)
TOPOLOGIES = ("cae2", "cae3", "cae1d", "cae1d-lite", "mlp")
DEFAULT_EDGE_FRACTION = {"cae1d": 0.3, "cae1d-lite": 0.3}  # edge augmentation unless --edge-fraction says otherwise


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
    progress: bool = True
    edge_fraction: float | None = None  # share of edge windows (data.edge_augment); None: the topology's default
    edge_rows: int = 60  # at most this many dark rows at an edge window's top or bottom

    def edge(self) -> float | None:
        """The edge-augmentation share in force (None: no augmentation, plain MSE)."""
        return self.edge_fraction if self.edge_fraction is not None else DEFAULT_EDGE_FRACTION.get(self.topology)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["snr_db"] = list(self.snr_db)
        return d


@dataclass
class TrainResult:
    model: nn.Module
    history: list[dict] = field(default_factory=list)
    best_val: float = float("inf")
    best_epoch: int = -1
    epochs_run: int = 0
    seconds: float = 0.0
    stopped: str = ""
    config: TrainConfig | None = None


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def weight_penalty(model: nn.Module, l1: float, l2: float) -> torch.Tensor:
    """L1 + L2 penalty over the weights (not the biases), as Keras' l1_l2 kernel regulariser."""
    total = torch.zeros(())  # noqa: the penalty graph starts here
    for name, p in model.named_parameters():
        if p.ndim > 1:
            total = total.to(p.device)
            if l1:
                total = total + l1 * p.abs().sum()
            if l2:
                total = total + l2 * (p * p).sum()
    return total


def forward(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The model's output in the target's shape (N, 1, rows, cols) whatever the topology.

    The MLP sees the column mean of a tall window of ``rows + taps - 1`` rows
    (see :func:`mlp_split`) and answers for its ``rows`` central rows, the row
    ``(taps - 1) // 2`` below each 500-row span's first row, so it always has real
    context, as on a full-frame column.
    """
    if isinstance(model, nets.MLPEqualizer):
        out = model(x.mean(dim=3))  # (N, 1, rows_in - taps + 1)
        return out[..., None].expand(-1, -1, -1, x.shape[3])
    return model(x)


def output_and_target(model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """What the loss compares: the cae1d head's one column against one target column (all are equal), else
    :func:`forward` against the whole target."""
    if isinstance(model, nets1d.ColumnCAE):
        return model.profile(x), y[..., :1]
    return forward(model, x), y


def masked_mse(out: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """MSE over the rows where ``mask`` (N, 1, rows, 1) is 1 (all rows without a mask)."""
    d = (out - target) ** 2
    if mask is None:
        return d.mean()
    return (d * mask).sum() / mask.expand_as(d).sum()


def mlp_split(gcfg, pairs: int, val_fraction: float, seed: int, taps: int = 500) -> data.Split:
    """Training pairs for the MLP: inputs of 256 + taps - 1 rows, targets cropped to the 256 rows it answers for."""
    from dataclasses import replace

    rows = gcfg.rows
    tall = replace(gcfg, rows=rows + taps - 1)
    sp = data.make_split(tall, pairs, val_fraction, seed, chunk=1000)
    lo = (taps - 1) // 2
    crop = lambda y: np.ascontiguousarray(y[:, :, lo : lo + rows])  # noqa: E731
    return data.Split(sp.x_train, crop(sp.y_train), sp.x_val, crop(sp.y_val))


def evaluate(model: nn.Module, x: np.ndarray, y: np.ndarray, device: torch.device, batch: int = 256,
             mask: np.ndarray | None = None) -> float:
    """Mean squared error over a set (no penalty); with ``mask`` (n, 1, rows, 1), over its rows only."""
    model.eval()
    tot, n = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb = torch.from_numpy(x[i : i + batch]).to(device)
            out, yb = output_and_target(model, xb, torch.from_numpy(y[i : i + batch]).to(device))
            if mask is None:
                tot += float(((out - yb) ** 2).mean()) * len(xb)
                n += len(xb)
            else:
                mb = torch.from_numpy(mask[i : i + batch]).to(device)
                tot += float((((out - yb) ** 2) * mb).sum())
    if mask is not None:
        return tot / float(mask.sum())
    return tot / max(n, 1)


def save_checkpoint(path: Path, model, opt, cfg: TrainConfig, epoch: int, history, best_val, best_state,
                    best_epoch, bad_epochs, rng_state, seconds, finished=False, stopped="") -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(
        {
            "format": "occ-train-checkpoint/1",
            "config": cfg.to_dict(),
            "arch": model.cfg.to_dict() if hasattr(model, "cfg") else {"mlp": True, "taps": model.taps},
            "epoch": epoch,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "history": history,
            "best_val": best_val,
            "best_state": best_state,
            "best_epoch": best_epoch,
            "bad_epochs": bad_epochs,
            "rng": rng_state,
            "seconds": seconds,
            "finished": finished,
            "stopped": stopped,
        },
        tmp,
    )
    os.replace(tmp, path)


def load_onnx_weights(path: str | Path) -> nn.Module:
    """A torch model holding the weights of an ONNX file exported by ``trainer.export`` (its card gives the layout)."""
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(str(path))
    meta = {p.key: p.value for p in proto.metadata_props}
    card = json.loads(meta.get("card", "{}"))
    arch = card.get("architecture")
    if not arch:
        raise ValueError(f"{path}: no architecture in its card; not exported by trainer.export")
    cae = "stages" in arch or "filters" in arch
    model = build_model(TrainConfig(), arch) if cae else nets.MLPEqualizer(arch["taps"], arch["hidden"])
    prefix = "" if cae else "mlp."
    weights = {i.name: torch.from_numpy(numpy_helper.to_array(i).copy()) for i in proto.graph.initializer}
    state = {}
    for name in model.state_dict():
        key = prefix + name
        if key not in weights:
            raise ValueError(f"{path}: weight {key} not found in the ONNX graph")
        state[name] = weights[key]
    model.load_state_dict(state)
    return model


def build_model(cfg: TrainConfig, arch: dict | None = None) -> nn.Module:
    """The untrained network: ``arch`` (a card's or checkpoint's architecture) if it names a CAE, else the topology's."""
    if arch is not None and "stages" in arch:
        return nets.CAE(nets.CAEConfig.from_dict(arch))
    if arch is not None and "filters" in arch:
        return nets1d.ColumnCAE(nets1d.CAE1DConfig.from_dict(arch))
    if cfg.topology in nets1d.TOPOLOGIES:
        return nets1d.build(cfg.topology)
    return nets.build(cfg.topology)


def train(cfg: TrainConfig, checkpoint: str | Path | None = None, resume: bool = False,
          split: data.Split | None = None, arch: nets.CAEConfig | None = None, on_epoch=None) -> TrainResult:
    """Train per ``cfg``; returns the model holding the best validation weights.

    ``split`` overrides the generated data (tests, HPO); ``arch`` overrides the
    topology with any CAE layout; ``on_epoch(epoch, val_loss)`` may raise to stop
    (Optuna pruning).
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    model = nets.CAE(arch) if arch is not None else build_model(cfg)
    ckpt_path = Path(checkpoint) if checkpoint else None
    state = None
    if resume:
        if ckpt_path is None or not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        state = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        model = build_model(cfg, state["arch"])
        model.load_state_dict(state["model"])
    elif cfg.init_from and str(cfg.init_from).endswith(".onnx"):
        model = load_onnx_weights(cfg.init_from)
    elif cfg.init_from:
        init = torch.load(cfg.init_from, map_location="cpu", weights_only=False)
        if "model" in init:  # an occ-train checkpoint
            model = build_model(cfg, init.get("arch"))
            model.load_state_dict(init.get("best_state") or init["model"])
        else:  # a bare state dict of the topology's network (as build/train/*.pt of earlier cae1d runs)
            model.load_state_dict(init)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    t0 = time.monotonic()
    if split is None:
        gcfg = data.make_config(cfg.exposure_us, cfg.row_period_us, cfg.symbol_us, cfg.snr_db, cfg.snr_domain)
        if cfg.topology == "mlp":
            split = mlp_split(gcfg, cfg.pairs, cfg.val_fraction, cfg.seed, getattr(model, "taps", 500))
        else:
            split = data.make_split(gcfg, cfg.pairs, cfg.val_fraction, cfg.seed)
    gen_seconds = time.monotonic() - t0
    edge = cfg.edge()
    if edge is not None and split.x_train.shape[2] != split.y_train.shape[2]:
        raise ValueError(f"edge augmentation needs inputs and targets of the same rows; not for {cfg.topology}")
    x_val, val_mask = split.x_val, None
    if edge is not None:  # validation windows carry the same share of edges, one fixed draw, loss masked alike
        x_val, val_mask = data.edge_augment(split.x_val, np.random.default_rng(cfg.seed + 1), edge, cfg.edge_rows)

    history: list[dict] = []
    best_val, best_state, best_epoch, bad, start_epoch, prior = float("inf"), None, -1, 0, 0, 0.0
    rng = np.random.default_rng(cfg.seed)
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        history = state["history"]
        best_val, best_state, best_epoch = state["best_val"], state["best_state"], state["best_epoch"]
        bad, start_epoch, prior = state["bad_epochs"], state["epoch"] + 1, state["seconds"]
        rng.bit_generator.state = state["rng"]
    elif cfg.init_from:
        best_val = evaluate(model, x_val, split.y_val, device, mask=val_mask)
        best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        history.append({"epoch": -1, "train_loss": None, "val_loss": best_val, "seconds": 0.0,
                        "note": f"initial weights from {cfg.init_from}"})

    iterator = range(start_epoch, cfg.epochs)
    if state is not None and (bad >= cfg.patience or
                              (cfg.max_minutes is not None and prior / 60 >= cfg.max_minutes)):
        iterator = range(0)  # the run had stopped early (patience or time budget): nothing left to do
    stopped = "max epochs"
    n = len(split.x_train)
    bs = cfg.batch_size
    use_bar = cfg.progress and sys.stderr.isatty() or cfg.progress == "force"
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    t_start = time.monotonic()
    for epoch in iterator:
        model.train()
        order = rng.permutation(n)
        steps = -(-n // bs)
        bar = tqdm(total=steps, desc=f"{cfg.topology}@{cfg.exposure_us:g}us epoch {epoch + 1}/{cfg.epochs}",
                   unit="step", disable=not (cfg.progress and tqdm), leave=False, file=sys.stderr,
                   mininterval=1.0 if use_bar else 30.0) if tqdm else None
        run_loss, seen = 0.0, 0
        te = time.monotonic()
        for s in range(steps):
            idx = order[s * bs : (s + 1) * bs]
            xa, mb = split.x_train[idx], None
            if edge is not None:  # drawn from the batch-order generator, so a resumed run draws the same
                xa, mask = data.edge_augment(xa, rng, edge, cfg.edge_rows)
                mb = torch.from_numpy(mask).to(device)
            xb = torch.from_numpy(xa).to(device)
            yb = torch.from_numpy(split.y_train[idx]).to(device)
            opt.zero_grad(set_to_none=True)
            mse = masked_mse(*output_and_target(model, xb, yb), mb)
            loss = mse + weight_penalty(model, cfg.l1, cfg.l2)
            loss.backward()
            opt.step()
            run_loss += float(mse.detach()) * len(idx)
            seen += len(idx)
            if bar is not None:
                bar.update(1)
                if s % 20 == 0:
                    bar.set_postfix(mse=f"{run_loss / seen:.4g}")
        if bar is not None:
            bar.close()
        train_loss = run_loss / max(seen, 1)
        val = evaluate(model, x_val, split.y_val, device, mask=val_mask)
        secs = time.monotonic() - te
        history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val, "seconds": round(secs, 2)})
        improved = val < best_val - cfg.min_delta
        if improved:
            best_val, best_epoch, bad = val, epoch, 0
            best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
        if cfg.progress:
            print(f"[occ-train] {cfg.topology}@{cfg.exposure_us:g}us epoch {epoch + 1}/{cfg.epochs}: "
                  f"train mse {train_loss:.5f}  val mse {val:.5f}{'  *best' if improved else ''}  "
                  f"({secs:.0f} s, {seen / secs:.0f} samples/s)", file=sys.stderr, flush=True)
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, model, opt, cfg, epoch, history, best_val, best_state, best_epoch, bad,
                            rng.bit_generator.state, prior + time.monotonic() - t_start)
        if on_epoch is not None:
            on_epoch(epoch, val)
        if bad >= cfg.patience:
            stopped = f"early stop: no improvement for {cfg.patience} epochs"
            break
        if cfg.max_minutes is not None and (prior + time.monotonic() - t_start) / 60 >= cfg.max_minutes:
            stopped = f"time budget of {cfg.max_minutes:g} min reached"
            break
    if state is not None and len(iterator) == 0:
        if state.get("stopped"):
            stopped = state["stopped"]
        elif bad >= cfg.patience:
            stopped = f"early stop: no improvement for {cfg.patience} epochs"
        elif cfg.max_minutes is not None and prior / 60 >= cfg.max_minutes:
            stopped = f"time budget of {cfg.max_minutes:g} min reached"
    elif ckpt_path is not None and history:
        save_checkpoint(ckpt_path, model, opt, cfg, history[-1]["epoch"], history, best_val, best_state, best_epoch,
                        bad, rng.bit_generator.state, prior + time.monotonic() - t_start, finished=True,
                        stopped=stopped)
    if best_state is not None:
        model.load_state_dict(best_state)
    model.cpu().eval()
    seconds = prior + time.monotonic() - t_start + gen_seconds
    return TrainResult(model, history, best_val, best_epoch, len(history), seconds, stopped, cfg)


def card_for(res: TrainResult, reproduce: str = "", extra: dict | None = None) -> dict:
    """The model card of a result: ``trainer.export.make_card``'s fields, the topology's own (cae1d: its
    layout, MACs per window, output) and the edge augmentation when it was on."""
    from . import export

    card = export.make_card(res, reproduce=reproduce, extra=extra)
    edge = res.config.edge()
    if edge is not None:
        d = card["data"]
        card["data"] = {"generator": d["generator"], "pairs": d["pairs"],
                        "edge_augmentation": {"fraction": edge, "max_dark_rows": res.config.edge_rows}} | d
    own = nets1d.card_fields(res.model) if isinstance(res.model, nets1d.ColumnCAE) else {}
    merged = {}
    for key, value in card.items():
        merged[key] = own.get(key, value)
        if key == "params":  # the topology's new fields go after the parameter count
            merged |= {k: v for k, v in own.items() if k not in card}
    return merged


def export_checked(res: TrainResult, out: str | Path, reproduce: str = "", extra: dict | None = None,
                   check: bool = True, threads: int = 1) -> dict:
    """Export ``res`` to ``out`` (ONNX) and its card beside it (.json); returns the card.

    With ``check``, the exported model's hard chip decisions are measured on fresh
    windows of its exposure at 30 dB (``trainer.make_models.measure_chip_accuracy``,
    the shipped-model bar) and the figure goes into the card and the ONNX metadata.
    """
    from . import export, make_models

    out = Path(out)
    card = card_for(res, reproduce, extra)
    export.export_onnx(res.model, out, export.metadata_from_card(card))
    if check:
        acc = make_models.measure_chip_accuracy(out, threads=threads)
        acc["bar"] = make_models.CHECK_BAR
        acc["passed"] = acc["accuracy"] >= make_models.CHECK_BAR
        card["chip_check"] = acc
        export.export_onnx(res.model, out, export.metadata_from_card(card))  # the embedded card carries it too
    export.write_card(card, out.with_suffix(".json"))
    return card


def machine_description() -> str:
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return f"{platform.machine()} {platform.system()}, {os.cpu_count()} logical CPUs, {gpu}, torch {torch.__version__}"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="occ-train",
        description="Train the paper's CAE, the column-combining cae1d or the MLP baseline on synthetic "
        "rolling-shutter images and export it to ONNX with a JSON model card.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="Example: occ-train --topology cae2 --exposure-us 444 --out models/cae2_444us.onnx "
        "(resume an interrupted run by repeating the command with --resume); "
        "occ-train --topology cae1d --exposure-us 161 --init-from models/cae1d_444us.onnx (fine-tune).",
    )
    d = TrainConfig()
    p.add_argument("--topology", choices=TOPOLOGIES, default=d.topology,
                   help="two-stage CAE, three-stage CAE (SPEC section 4), the column-combining CAE "
                   "(trainer.nets1d) or Younus et al.'s MLP")
    p.add_argument("--exposure-us", type=float, default=d.exposure_us, help="exposure time t_exp")
    p.add_argument("--row-period-us", type=float, default=d.row_period_us, help="row period Ts")
    p.add_argument("--symbol-us", type=float, default=d.symbol_us, help="Manchester chip time t_sym")
    p.add_argument("--pairs", type=int, default=d.pairs, help="synthetic (input, target) pairs, train + validation")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="share held out for validation")
    p.add_argument("--snr-db", type=float, nargs=2, metavar=("LO", "HI"), default=list(d.snr_db),
                   help="per-window SNR drawn uniformly in this range (dB)")
    p.add_argument("--snr-domain", choices=["camera", "normalised"], default=d.snr_domain,
                   help="camera: SPEC's linear-domain SNR; normalised: the paper's (noise after min-max, x0.5)")
    p.add_argument("--epochs", type=int, default=d.epochs, help="maximum epochs")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    p.add_argument("--l1", type=float, default=d.l1, help="L1 weight penalty factor")
    p.add_argument("--l2", type=float, default=d.l2, help="L2 weight penalty factor")
    p.add_argument("--edge-fraction", type=float, default=None, metavar="F",
                   help="edge augmentation: share of windows that cross a source edge (dark rows at the top or "
                   "bottom, loss masked there; the validation set gets one fixed draw). None: "
                   + ", ".join(f"{f:g} for {t}" for t, f in DEFAULT_EDGE_FRACTION.items())
                   + ", off for the others; 0 keeps the masked loss without edge windows")
    p.add_argument("--edge-rows", type=int, default=d.edge_rows, help="at most this many dark rows per edge window")
    p.add_argument("--patience", type=int, default=d.patience, help="early stopping: epochs without improvement")
    p.add_argument("--max-minutes", type=float, default=None, help="stop after the epoch that passes this wall time")
    p.add_argument("--seed", type=int, default=d.seed, help="seed for the data, the weights and the batch order")
    p.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (0: torch's default)")
    p.add_argument("--device", default=d.device, help="auto (GPU when present), cpu, cuda, cuda:1, ...")
    p.add_argument("--init-from", default=None, metavar="CKPT",
                   help="fine-tune: start from this checkpoint's best weights, or from an exported .onnx "
                   "(e.g. the neighbouring exposure's model)")
    p.add_argument("--checkpoint", default=None, metavar="PATH",
                   help="checkpoint written after every epoch (default: OUT with .pt)")
    p.add_argument("--resume", action="store_true", help="continue from --checkpoint")
    p.add_argument("--out", default=None, metavar="ONNX",
                   help="export the best model here (+ a .json card beside it); default models/<topology>_<exp>us.onnx")
    p.add_argument("--no-export", action="store_true", help="train and checkpoint only")
    p.add_argument("--no-check", action="store_true",
                   help="export without measuring the model's chip decisions at 30 dB (the card then has no chip_check)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or per-epoch lines")
    return p


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        topology=a.topology, exposure_us=a.exposure_us, row_period_us=a.row_period_us, symbol_us=a.symbol_us,
        pairs=a.pairs, val_fraction=a.val_fraction, snr_db=(a.snr_db[0], a.snr_db[1]), snr_domain=a.snr_domain,
        epochs=a.epochs, batch_size=a.batch_size, lr=a.lr, l1=a.l1, l2=a.l2, patience=a.patience,
        seed=a.seed, threads=a.threads, device=a.device, init_from=a.init_from, max_minutes=a.max_minutes,
        progress=not a.quiet, edge_fraction=a.edge_fraction, edge_rows=a.edge_rows,
    )


def default_out(cfg: TrainConfig) -> Path:
    return Path("models") / f"{cfg.topology}_{cfg.exposure_us:g}us.onnx"


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        cfg = config_from_args(a)
        data.make_config(cfg.exposure_us, cfg.row_period_us, cfg.symbol_us, cfg.snr_db, cfg.snr_domain)
        edge = cfg.edge()
        if edge is not None and (cfg.topology == "mlp" or not 0 <= edge <= 1 or not 1 <= cfg.edge_rows < 256):
            raise ValueError(f"--edge-fraction {edge:g} / --edge-rows {cfg.edge_rows}: need 0 <= F <= 1 and "
                             f"1 <= rows < 256, and a CAE topology (not {cfg.topology})")
    except ValueError as e:
        print(f"occ-train: error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else default_out(cfg)
    ckpt = Path(a.checkpoint) if a.checkpoint else out.with_suffix(".pt")
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    res = train(cfg, checkpoint=ckpt, resume=a.resume)
    print(f"[occ-train] best val mse {res.best_val:.5f} at epoch {res.best_epoch + 1}; {res.stopped}; "
          f"{res.seconds / 60:.1f} min", file=sys.stderr)
    if not a.no_export:
        reproduce = " ".join(["occ-train"] + (argv if argv is not None else sys.argv[1:]))
        card = export_checked(res, out, reproduce=reproduce, check=not a.no_check, threads=cfg.threads or 1)
        print(f"[occ-train] wrote {out} and {out.with_suffix('.json')} (val mse {card['val_loss']:.5f})",
              file=sys.stderr)
        cc = card.get("chip_check")
        if cc:
            print(f"[occ-train] chip check: {cc['errors']}/{cc['chips']} chip errors at {cc['snr_db']:g} dB "
                  f"({'passed' if cc['passed'] else 'BELOW'} the {cc['bar']:.1%} bar)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
