"""occ-train: train one CAE (or the MLP baseline) on the paper's synthetic data and export it.

Topologies: those of the registry ``trainer.nets`` (the paper's two- and
three-stage CAEs, the column-combining cae1d and cae1d-lite, Younus et al.'s
MLP).  Inputs are z-scored per 256x16 window, the loss is MSE plus an L1+L2
weight penalty, the optimiser Adam.  Noise is drawn per window, uniformly over
an SNR range (camera domain by default, docs/spec.md), so one model serves good
and harsh light.  Optional edge augmentation (``--edge-fraction``, on by
default for the column-combining CAEs) adds windows that cross a source's edge
and masks the loss on their dark rows; the validation set gets a fixed draw of
the same.  Early stopping restores the best validation weights.  A checkpoint
(``trainer.checkpoint``) is written after every epoch; ``--resume`` continues
from it.  The export (``trainer.export``) writes the ONNX model and its JSON
card and checks the model's hard chip decisions at 30 dB (``trainer.check``).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from torch import nn

from . import data, export, nets
from .checkpoint import load as load_checkpoint
from .checkpoint import model_of
from .checkpoint import save as save_checkpoint
from .config import DEFAULT_SNR_DB, TrainConfig, TrainResult

try:
    from tqdm import tqdm
except ImportError:  # pragma: no cover
    tqdm = None

__all__ = ["DEFAULT_SNR_DB", "TrainConfig", "TrainResult", "train", "main"]


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def weight_penalty(model: nn.Module, l1: float, l2: float) -> torch.Tensor:
    """L1 + L2 penalty over the weights (not the biases), as Keras' l1_l2 kernel regulariser."""
    total = torch.zeros(())  # the penalty graph starts here
    for p in model.parameters():
        if p.ndim > 1:
            total = total.to(p.device)
            if l1:
                total = total + l1 * p.abs().sum()
            if l2:
                total = total + l2 * (p * p).sum()
    return total


def masked_mse(out: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """MSE over the rows where ``mask`` (N, 1, rows, 1) is 1 (all rows without a mask)."""
    d = (out - target) ** 2
    if mask is None:
        return d.mean()
    return (d * mask).sum() / mask.expand_as(d).sum()


def evaluate(model: nn.Module, x: np.ndarray, y: np.ndarray, device: torch.device, batch: int = 256,
             mask: np.ndarray | None = None) -> float:
    """Mean squared error over a set (no penalty); with ``mask`` (n, 1, rows, 1), over its rows only."""
    family = nets.family_of(model)
    model.eval()
    tot, n = 0.0, 0
    with torch.no_grad():
        for i in range(0, len(x), batch):
            xb = torch.from_numpy(x[i : i + batch]).to(device)
            out, yb = family.loss_pair(model, xb, torch.from_numpy(y[i : i + batch]).to(device))
            if mask is None:
                tot += float(((out - yb) ** 2).mean()) * len(xb)
                n += len(xb)
            else:
                mb = torch.from_numpy(mask[i : i + batch]).to(device)
                tot += float((((out - yb) ** 2) * mb).sum())
    if mask is not None:
        return tot / float(mask.sum())
    return tot / max(n, 1)


@dataclass
class Progress:
    """What early stopping tracks and a checkpoint keeps."""

    history: list[dict] = field(default_factory=list)
    best_val: float = float("inf")
    best_state: dict | None = None
    best_epoch: int = -1
    bad_epochs: int = 0
    start_epoch: int = 0
    prior_seconds: float = 0.0  # training time of the runs this one resumes

    def as_dict(self) -> dict[str, Any]:
        return {"history": self.history, "best_val": self.best_val, "best_state": self.best_state,
                "best_epoch": self.best_epoch, "bad_epochs": self.bad_epochs}

    @staticmethod
    def from_checkpoint(state: dict) -> "Progress":
        return Progress(state["history"], state["best_val"], state["best_state"], state["best_epoch"],
                        state["bad_epochs"], state["epoch"] + 1, state["seconds"])

    def keep_best(self, model: nn.Module, val: float, epoch: int) -> None:
        self.best_val, self.best_epoch, self.bad_epochs = val, epoch, 0
        self.best_state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}


def initial_model(cfg: TrainConfig, arch: Any = None, state: dict | None = None) -> nn.Module:
    """The network to train: the topology's (or ``arch``'s) fresh one, a resumed checkpoint's, or the
    fine-tuning source's (``cfg.init_from``: an occ-train checkpoint, an exported .onnx, or a bare state dict)."""
    model = nets.from_config(arch) if arch is not None else nets.build(cfg.topology)  # draws the initial weights
    if state is not None:
        return model_of(state, cfg.topology)
    if cfg.init_from and str(cfg.init_from).endswith(".onnx"):
        return export.load_onnx_weights(cfg.init_from)
    if cfg.init_from:
        init = load_checkpoint(cfg.init_from)
        if "model" in init:  # an occ-train checkpoint
            return model_of(init, cfg.topology, best=True)
        model.load_state_dict(init)  # a bare state dict of the topology's network (as build/train/*.pt of earlier runs)
    return model


def training_data(cfg: TrainConfig, model: nn.Module, split: data.Split | None
                  ) -> tuple[data.Split, np.ndarray, np.ndarray | None]:
    """(pairs, validation inputs, validation mask): the topology's pairs unless ``split`` is given; with edge
    augmentation the validation windows carry the same share of edges (one fixed draw, loss masked alike)."""
    if split is None:
        gcfg = data.make_config(cfg.exposure_us, cfg.row_period_us, cfg.symbol_us, cfg.snr_db, cfg.snr_domain)
        split = nets.family_of(model).make_split(model, gcfg, cfg.pairs, cfg.val_fraction, cfg.seed)
    edge = cfg.edge()
    if edge is None:
        return split, split.x_val, None
    if split.x_train.shape[2] != split.y_train.shape[2]:
        raise ValueError(f"edge augmentation needs inputs and targets of the same rows; not for {cfg.topology}")
    x_val, val_mask = data.edge_augment(split.x_val, np.random.default_rng(cfg.seed + 1), edge, cfg.edge_rows)
    return split, x_val, val_mask


def run_epoch(model: nn.Module, opt: torch.optim.Optimizer, split: data.Split, rng: np.random.Generator,
              cfg: TrainConfig, device: torch.device, bar: Any = None) -> tuple[float, int]:
    """One pass over the training pairs in ``rng``'s order; returns (mean training MSE, pairs seen)."""
    family = nets.family_of(model)
    edge = cfg.edge()
    model.train()
    n, bs = len(split.x_train), cfg.batch_size
    order = rng.permutation(n)
    run_loss, seen = 0.0, 0
    for s in range(-(-n // bs)):
        idx = order[s * bs : (s + 1) * bs]
        xa, mb = split.x_train[idx], None
        if edge is not None:  # drawn from the batch-order generator, so a resumed run draws the same
            xa, mask = data.edge_augment(xa, rng, edge, cfg.edge_rows)
            mb = torch.from_numpy(mask).to(device)
        xb = torch.from_numpy(xa).to(device)
        yb = torch.from_numpy(split.y_train[idx]).to(device)
        opt.zero_grad(set_to_none=True)
        mse = masked_mse(*family.loss_pair(model, xb, yb), mb)
        loss = mse + weight_penalty(model, cfg.l1, cfg.l2)
        loss.backward()
        opt.step()
        run_loss += float(mse.detach()) * len(idx)
        seen += len(idx)
        if bar is not None:
            bar.update(1)
            if s % 20 == 0:
                bar.set_postfix(mse=f"{run_loss / seen:.4g}")
    return run_loss / max(seen, 1), seen


def _progress_bar(cfg: TrainConfig, epoch: int, steps: int) -> Any:
    if tqdm is None:
        return None
    use_bar = cfg.progress and sys.stderr.isatty() or cfg.progress == "force"
    return tqdm(total=steps, desc=f"{cfg.topology}@{cfg.exposure_us:g}us epoch {epoch + 1}/{cfg.epochs}",
                unit="step", disable=not cfg.progress, leave=False, file=sys.stderr,
                mininterval=1.0 if use_bar else 30.0)


def _stop_reason(cfg: TrainConfig, bad_epochs: int, minutes: float) -> str | None:
    if bad_epochs >= cfg.patience:
        return f"early stop: no improvement for {cfg.patience} epochs"
    if cfg.max_minutes is not None and minutes >= cfg.max_minutes:
        return f"time budget of {cfg.max_minutes:g} min reached"
    return None


def train(cfg: TrainConfig, checkpoint: str | Path | None = None, resume: bool = False,
          split: data.Split | None = None, arch: Any = None,
          on_epoch: Callable[[int, float], None] | None = None) -> TrainResult:
    """Train per ``cfg``; returns the model holding the best validation weights.

    ``checkpoint`` (a path) is written after every epoch; ``resume`` continues from it.
    ``split`` overrides the generated data (tests, HPO); ``arch`` overrides the topology with any
    family's config; ``on_epoch(epoch, val_loss)`` may raise to stop (Optuna pruning).
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = pick_device(cfg.device)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    ckpt_path = Path(checkpoint) if checkpoint else None
    state = None
    if resume:
        if ckpt_path is None or not ckpt_path.exists():
            raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
        state = load_checkpoint(ckpt_path)
    model = initial_model(cfg, arch, state).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)

    t0 = time.monotonic()
    split, x_val, val_mask = training_data(cfg, model, split)
    gen_seconds = time.monotonic() - t0

    rng = np.random.default_rng(cfg.seed)
    prog = Progress()
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        prog = Progress.from_checkpoint(state)
        rng.bit_generator.state = state["rng"]
    elif cfg.init_from:
        prog.keep_best(model, evaluate(model, x_val, split.y_val, device, mask=val_mask), -1)
        prog.history.append({"epoch": -1, "train_loss": None, "val_loss": prog.best_val, "seconds": 0.0,
                             "note": f"initial weights from {cfg.init_from}"})

    epochs = range(prog.start_epoch, cfg.epochs)
    if state is not None and _stop_reason(cfg, prog.bad_epochs, prog.prior_seconds / 60):
        epochs = range(0)  # the run had stopped early (patience or time budget): nothing left to do
    stopped = "max epochs"
    t_start = time.monotonic()

    def elapsed() -> float:
        return prog.prior_seconds + time.monotonic() - t_start

    for epoch in epochs:
        bar = _progress_bar(cfg, epoch, -(-len(split.x_train) // cfg.batch_size))
        te = time.monotonic()
        train_loss, seen = run_epoch(model, opt, split, rng, cfg, device, bar)
        if bar is not None:
            bar.close()
        val = evaluate(model, x_val, split.y_val, device, mask=val_mask)
        secs = time.monotonic() - te
        prog.history.append({"epoch": epoch, "train_loss": train_loss, "val_loss": val, "seconds": round(secs, 2)})
        improved = val < prog.best_val - cfg.min_delta
        if improved:
            prog.keep_best(model, val, epoch)
        else:
            prog.bad_epochs += 1
        if cfg.progress:
            print(f"[occ-train] {cfg.topology}@{cfg.exposure_us:g}us epoch {epoch + 1}/{cfg.epochs}: "
                  f"train mse {train_loss:.5f}  val mse {val:.5f}{'  *best' if improved else ''}  "
                  f"({secs:.0f} s, {seen / secs:.0f} samples/s)", file=sys.stderr, flush=True)
        if ckpt_path is not None:
            save_checkpoint(ckpt_path, model, opt, cfg, epoch, prog.as_dict(), rng.bit_generator.state, elapsed())
        if on_epoch is not None:
            on_epoch(epoch, val)
        reason = _stop_reason(cfg, prog.bad_epochs, elapsed() / 60)
        if reason:
            stopped = reason
            break
    if state is not None and len(epochs) == 0:
        stopped = state.get("stopped") or _stop_reason(cfg, prog.bad_epochs, prog.prior_seconds / 60) or stopped
    elif ckpt_path is not None and prog.history:
        save_checkpoint(ckpt_path, model, opt, cfg, prog.history[-1]["epoch"], prog.as_dict(),
                        rng.bit_generator.state, elapsed(), finished=True, stopped=stopped)
    if prog.best_state is not None:
        model.load_state_dict(prog.best_state)
    model.cpu().eval()
    return TrainResult(model, prog.history, prog.best_val, prog.best_epoch, len(prog.history),
                       elapsed() + gen_seconds, stopped, cfg)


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
    p.add_argument("--topology", choices=list(nets.TOPOLOGIES), default=d.topology,
                   help="two-stage CAE, three-stage CAE (docs/spec.md), the column-combining CAEs "
                   "(trainer.nets.column) or Younus et al.'s MLP")
    p.add_argument("--exposure-us", type=float, default=d.exposure_us, help="exposure time t_exp")
    p.add_argument("--row-period-us", type=float, default=d.row_period_us, help="row period Ts")
    p.add_argument("--symbol-us", type=float, default=d.symbol_us, help="Manchester chip time t_sym")
    p.add_argument("--pairs", type=int, default=d.pairs, help="synthetic (input, target) pairs, train + validation")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="share held out for validation")
    p.add_argument("--snr-db", type=float, nargs=2, metavar=("LO", "HI"), default=list(d.snr_db),
                   help="per-window SNR drawn uniformly in this range (dB)")
    p.add_argument("--snr-domain", choices=["camera", "normalised"], default=d.snr_domain,
                   help="camera: the linear-domain SNR of docs/spec.md; normalised: the paper's (noise after min-max, x0.5)")
    p.add_argument("--epochs", type=int, default=d.epochs, help="maximum epochs")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    p.add_argument("--l1", type=float, default=d.l1, help="L1 weight penalty factor")
    p.add_argument("--l2", type=float, default=d.l2, help="L2 weight penalty factor")
    p.add_argument("--edge-fraction", type=float, default=None, metavar="F",
                   help="edge augmentation: share of windows that cross a source edge (dark rows at the top or "
                   "bottom, loss masked there; the validation set gets one fixed draw). None: "
                   + ", ".join(f"{t.edge_fraction:g} for {t.name}" for t in nets.TOPOLOGIES.values()
                               if t.edge_fraction is not None)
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


def _checked_config(a: argparse.Namespace) -> TrainConfig:
    """The run's config, or ValueError naming what is wrong with the arguments."""
    cfg = config_from_args(a)
    data.make_config(cfg.exposure_us, cfg.row_period_us, cfg.symbol_us, cfg.snr_db, cfg.snr_domain)
    edge = cfg.edge()
    same_rows = nets.TOPOLOGIES[cfg.topology].family.same_rows
    if edge is not None and (not same_rows or not 0 <= edge <= 1 or not 1 <= cfg.edge_rows < 256):
        raise ValueError(f"--edge-fraction {edge:g} / --edge-rows {cfg.edge_rows}: need 0 <= F <= 1 and "
                         f"1 <= rows < 256, and a CAE topology (not {cfg.topology})")
    return cfg


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    try:
        cfg = _checked_config(a)
    except ValueError as e:
        print(f"occ-train: error: {e}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else default_out(cfg)
    ckpt = Path(a.checkpoint) if a.checkpoint else out.with_suffix(".pt")
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    res = train(cfg, ckpt, resume=a.resume)
    print(f"[occ-train] best val mse {res.best_val:.5f} at epoch {res.best_epoch + 1}; {res.stopped}; "
          f"{res.seconds / 60:.1f} min", file=sys.stderr)
    if not a.no_export:
        reproduce = " ".join(["occ-train"] + (argv if argv is not None else sys.argv[1:]))
        card = export.export_trained(res, out, reproduce=reproduce, check_chips=not a.no_check,
                                     threads=cfg.threads or 1)
        print(f"[occ-train] wrote {out} and {out.with_suffix('.json')} (val mse {card['val_loss']:.5f})",
              file=sys.stderr)
        cc = card.get("chip_check")
        if cc:
            print(f"[occ-train] chip check: {cc['errors']}/{cc['chips']} chip errors at {cc['snr_db']:g} dB "
                  f"({'passed' if cc['passed'] else 'BELOW'} the {cc['bar']:.1%} bar)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
