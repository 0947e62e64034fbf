"""A column-combining CAE ("cae1d"): takes the paper's 256x16 windows, then works in one dimension.

Every column of the ROI carries the same rolling-shutter signal, so the first
layer is a convolution whose kernel spans all 16 columns ("valid" across the
columns, "same" along the rows): it learns the column weighting and the first
row filter at once and leaves a (C, 256, 1) feature map.  The rest of the
autoencoder is the paper's layout (Conv/ReLU/MaxPool encoder, Conv/ReLU/
UpSampling decoder, 1-filter sigmoid head) with row-only kernels (k x 1) and
row-only pooling (2 x 1).  The head's (N, 1, 256, 1) output is broadcast back
to (N, 1, 256, 16) inside the graph, so the model keeps the shipped-model
contract of ``receiver.models`` (input and output (N, 1, 256, 16)) and the CAE
equalizer runs it unchanged.

It costs about 5.4 M multiply-accumulates per window against the two-stage
CAE's 46.8 M (``macs_per_window``); docs/speed.md has the measured figures.

Training uses the same generator, input z-scoring, loss (MSE plus the L1/L2
weight penalty) and optimiser (Adam) as ``trainer.train``; the model is
exported with ``trainer.export.export_onnx`` and a JSON card like the others:

    python -m trainer.nets1d --exposure-us 444            # -> models/cae1d_444us.onnx + .json
    python -m trainer.nets1d --exposure-us 161 --init-from models/cae1d_444us.pt
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

WINDOW = (256, 16)
REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class CAE1DConfig:
    """``filters[i]``/``kernels[i]`` (rows) per encoder stage, each followed by a (2 x 1) max-pool.

    Stage 0's kernel spans all the window's columns.  The decoder mirrors the
    encoder (reverse order, same filters and kernels, (2 x 1) upsampling).
    """

    filters: tuple[int, ...] = (24, 48, 48)
    kernels: tuple[int, ...] = (9, 7, 5)
    out_kernel: int = 9
    name: str = "cae1d"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["filters"], d["kernels"] = list(self.filters), list(self.kernels)
        return d

    @staticmethod
    def from_dict(d: dict) -> "CAE1DConfig":
        return CAE1DConfig(tuple(int(f) for f in d["filters"]), tuple(int(k) for k in d["kernels"]),
                           int(d["out_kernel"]), d.get("name", "cae1d"))


CAE1D = CAE1DConfig()
TOPOLOGIES = {"cae1d": CAE1D}


def _rows_conv(cin: int, cout: int, k: int, cols: int = 1, transposed: bool = False) -> nn.Sequential:
    """'same' along the rows (Keras padding for even k, as ``trainer.nets``), 'valid' across ``cols`` columns."""
    top, bottom = ((k // 2, (k - 1) // 2) if transposed else ((k - 1) // 2, k // 2))
    return nn.Sequential(nn.ZeroPad2d((0, 0, top, bottom)), nn.Conv2d(cin, cout, (k, cols)))


class ColumnCAE(nn.Module):
    """(N, 1, 256, 16) z-scored windows -> (N, 1, 256, 16) sigmoid chip levels (identical columns)."""

    def __init__(self, cfg: CAE1DConfig = CAE1D, cols: int = WINDOW[1]):
        super().__init__()
        self.cfg = cfg
        self.cols = cols
        layers: list[nn.Module] = []
        cin, width = 1, cols
        for f, k in zip(cfg.filters, cfg.kernels):
            layers += [_rows_conv(cin, f, k, width), nn.ReLU(), nn.MaxPool2d((2, 1), (2, 1))]
            cin, width = f, 1
        self.encoder = nn.Sequential(*layers)
        layers = []
        for f, k in zip(reversed(cfg.filters), reversed(cfg.kernels)):
            layers += [_rows_conv(cin, f, k, transposed=True), nn.ReLU(),
                       nn.Upsample(scale_factor=(2.0, 1.0), mode="nearest")]
            cin = f
        self.decoder = nn.Sequential(*layers)
        self.head = nn.Sequential(_rows_conv(cin, 1, cfg.out_kernel), nn.Sigmoid())

    def profile(self, x: torch.Tensor) -> torch.Tensor:
        """(N, 1, rows, cols) -> (N, 1, rows, 1): the chip level per row."""
        return self.head(self.decoder(self.encoder(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.profile(x).expand(-1, -1, -1, self.cols)


def build(topology: str | CAE1DConfig = "cae1d") -> ColumnCAE:
    if isinstance(topology, CAE1DConfig):
        return ColumnCAE(topology)
    if topology not in TOPOLOGIES:
        raise ValueError(f"unknown 1-D topology {topology!r}; known: {sorted(TOPOLOGIES)}")
    return ColumnCAE(TOPOLOGIES[topology])


def count_params(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def macs_per_window(cfg: CAE1DConfig = CAE1D, rows: int = WINDOW[0], cols: int = WINDOW[1]) -> int:
    """Multiply-accumulates of one window through the convolutions (pooling, ReLU, sigmoid not counted)."""
    macs, cin, r, width = 0, 1, rows, cols
    for f, k in zip(cfg.filters, cfg.kernels):
        macs += r * f * cin * k * width
        cin, width, r = f, 1, r // 2
    for f, k in zip(reversed(cfg.filters), reversed(cfg.kernels)):
        macs += r * f * cin * k
        cin, r = f, r * 2
    return macs + r * cin * cfg.out_kernel


LAYOUT = ("Conv (k x 16, valid across columns) then row-only Conv/MaxPool 2x1 encoder, Conv/Upsample 2x1 decoder, "
          "sigmoid head broadcast to 16 columns")
OUTPUT = ("same shape as input (all 16 columns equal): sigmoid chip level at the start of each row's "
          "exposure")


def card_fields(model: ColumnCAE) -> dict:
    """What a model card says about this network beyond the fields every card has (``trainer.train`` merges them)."""
    return {"architecture": model.cfg.to_dict() | {"layout": LAYOUT}, "macs_per_window": macs_per_window(model.cfg),
            "output": OUTPUT}


# ----------------------------------------------------------------------------- training
@dataclass
class Train1DConfig:
    exposure_us: float = 444.0
    row_period_us: float = 18.904
    symbol_us: float = 94.5
    pairs: int = 24_000
    val_fraction: float = 0.1
    snr_db: tuple[float, float] = (0.0, 40.0)
    snr_domain: str = "camera"
    epochs: int = 20
    batch_size: int = 32
    lr: float = 1e-3
    l1: float = 1e-8
    l2: float = 1e-7
    patience: int = 4
    seed: int = 0
    threads: int = 1
    max_minutes: float | None = None
    init_from: str | None = None  # a .pt state dict written by this module (fine-tuning)
    edge_fraction: float = 0.3  # share of training windows that end at a source edge (see edge_augment)
    edge_rows: int = 60  # at most this many dark rows at the window's top or bottom

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["snr_db"] = list(self.snr_db)
        return d


def edge_augment(x: np.ndarray, rng: np.random.Generator, fraction: float, max_rows: int):
    """Windows that cross the edge of the lit rows, as the receiver's ROI windows do at a source's ends.

    For ``fraction`` of the windows, 1..``max_rows`` rows at the top or the bottom
    are replaced by a dark level (below the window's minimum) plus the window's
    noise, and the window is z-scored again.  Returns (x, mask): the loss is taken
    only where ``mask`` is 1 (no chip can be recovered from dark rows).  The
    paper's generator has no such windows; without them the 1-D model's wide
    receptive field lets the dark rows spoil the last chips before an edge.
    """
    from . import data

    x = x.copy()
    mask = np.ones((x.shape[0], 1, x.shape[2], 1), np.float32)
    pick = np.nonzero(rng.random(len(x)) < fraction)[0]
    for i in pick:
        k = int(rng.integers(1, max_rows + 1))
        w = x[i, 0]
        noise = np.std(np.diff(w, axis=1)) / np.sqrt(2)
        dark = w.min() - rng.uniform(0.0, 0.5) * (w.max() - w.min())
        rows = slice(0, k) if rng.random() < 0.5 else slice(w.shape[0] - k, w.shape[0])
        w[rows] = dark + noise * rng.standard_normal(w[rows].shape)
        mask[i, 0, rows] = 0.0
    if len(pick):
        x[pick] = data.zscore(x[pick])
    return x, mask


def train_1d(cfg: Train1DConfig, arch: CAE1DConfig = CAE1D, progress: bool = True, split=None):
    """Train a cae1d; returns (model with the best validation weights, history, best val MSE, seconds)."""
    from . import data
    from .train import weight_penalty

    torch.set_num_threads(max(1, cfg.threads))
    torch.manual_seed(cfg.seed)
    t0 = time.monotonic()
    model = ColumnCAE(arch)
    if cfg.init_from:
        model.load_state_dict(torch.load(cfg.init_from, map_location="cpu", weights_only=True))
    if split is None:
        gcfg = data.make_config(cfg.exposure_us, cfg.row_period_us, cfg.symbol_us, cfg.snr_db, cfg.snr_domain)
        split = data.make_split(gcfg, cfg.pairs, cfg.val_fraction, cfg.seed)
    # validation windows carry the same share of source edges as training (fixed draw), loss masked alike
    vx, vmask = edge_augment(split.x_val, np.random.default_rng(cfg.seed + 1), cfg.edge_fraction, cfg.edge_rows)
    vy = split.y_val[:, :, :, :1]

    def evaluate(model, *_):
        model.eval()
        tot = 0.0
        with torch.no_grad():
            for i in range(0, len(vx), 256):
                m = torch.from_numpy(vmask[i : i + 256])
                d = (model.profile(torch.from_numpy(vx[i : i + 256])) - torch.from_numpy(vy[i : i + 256])) ** 2
                tot += float((d * m).sum())
        return tot / float(vmask.sum())

    device = torch.device("cpu")
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    rng = np.random.default_rng(cfg.seed)
    best, best_state, best_epoch, bad, history = float("inf"), None, -1, 0, []
    if cfg.init_from:
        best = evaluate(model, split.x_val, split.y_val, device)
        best_state = {k: v.clone() for k, v in model.state_dict().items()}
        history.append({"epoch": -1, "train_loss": None, "val_loss": best, "seconds": 0.0,
                        "note": f"initial weights from {cfg.init_from}"})
    n, bs = len(split.x_train), cfg.batch_size
    stopped = "max epochs"
    for epoch in range(cfg.epochs):
        te = time.monotonic()
        model.train()
        order = rng.permutation(n)
        tot, seen = 0.0, 0
        for s in range(0, n, bs):
            idx = order[s : s + bs]
            xa, mask = edge_augment(split.x_train[idx], rng, cfg.edge_fraction, cfg.edge_rows)
            xb, mb = torch.from_numpy(xa), torch.from_numpy(mask)
            yb = torch.from_numpy(split.y_train[idx][:, :, :, :1])  # every target column is the same
            opt.zero_grad(set_to_none=True)
            mse = (((model.profile(xb) - yb) ** 2) * mb).sum() / mb.sum()
            (mse + weight_penalty(model, cfg.l1, cfg.l2)).backward()
            opt.step()
            tot += float(mse.detach()) * len(idx)
            seen += len(idx)
        val = evaluate(model, split.x_val, split.y_val, device)
        secs = time.monotonic() - te
        history.append({"epoch": epoch, "train_loss": tot / seen, "val_loss": val, "seconds": round(secs, 2)})
        if val < best:
            best, best_epoch, bad = val, epoch, 0
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        else:
            bad += 1
        if progress:
            print(f"[cae1d@{cfg.exposure_us:g}us] epoch {epoch + 1}/{cfg.epochs}: train mse {tot / seen:.5f} "
                  f"val mse {val:.5f}{' *best' if best_epoch == epoch else ''} ({secs:.0f} s)",
                  file=sys.stderr, flush=True)
        if bad >= cfg.patience:
            stopped = f"early stop: no improvement for {cfg.patience} epochs"
            break
        if cfg.max_minutes is not None and (time.monotonic() - t0) / 60 >= cfg.max_minutes:
            stopped = f"time budget of {cfg.max_minutes:g} min reached"
            break
    model.load_state_dict(best_state)
    model.eval()
    return model, history, best, best_epoch, stopped, time.monotonic() - t0


def make_card(model: ColumnCAE, cfg: Train1DConfig, history, best, best_epoch, stopped, seconds,
              reproduce: str) -> dict:
    from .train import machine_description

    name = f"{model.cfg.name}_{cfg.exposure_us:g}us"
    train_losses = [h["train_loss"] for h in history if h.get("train_loss") is not None]
    return {
        "format": "occ-rx-model/1",
        "name": name,
        "topology": model.cfg.name,
        "architecture": model.cfg.to_dict() | {"layout": "Conv (k x 16, valid across columns) then row-only "
                                                         "Conv/MaxPool 2x1 encoder, Conv/Upsample 2x1 decoder, "
                                                         "sigmoid head broadcast to 16 columns"},
        "params": count_params(model),
        "macs_per_window": macs_per_window(model.cfg),
        "version": _dt.date.today().isoformat(),
        "scene": {"exposure_us": cfg.exposure_us, "row_period_us": cfg.row_period_us, "symbol_us": cfg.symbol_us,
                  "esr": round(cfg.exposure_us / cfg.symbol_us, 4), "window": list(WINDOW)},
        "input": "(N,1,256,16) float32, z-scored per window (mean 0, std 1)",
        "output": "same shape as input (all 16 columns equal): sigmoid chip level at the start of each row's "
                  "exposure",
        "data": {"generator": "trainer.generator (paper Section 4.1)", "pairs": cfg.pairs,
                 "edge_augmentation": {"fraction": cfg.edge_fraction, "max_dark_rows": cfg.edge_rows},
                 "val_fraction": cfg.val_fraction, "snr_db": list(cfg.snr_db), "snr_domain": cfg.snr_domain,
                 "seed": cfg.seed},
        "training": {"optimizer": "Adam", "lr": cfg.lr, "batch_size": cfg.batch_size,
                     "loss": "MSE + L1/L2 weight penalty", "l1": cfg.l1, "l2": cfg.l2,
                     "epochs_run": sum(1 for h in history if h["epoch"] >= 0), "max_epochs": cfg.epochs,
                     "best_epoch": best_epoch + 1, "stopped": stopped, "patience": cfg.patience,
                     "init_from": cfg.init_from, "history": history, "seconds": round(seconds, 1),
                     "machine": machine_description(), "threads": cfg.threads},
        "train_loss": train_losses[-1] if train_losses else None,
        "val_loss": best,
        "reproduce": reproduce,
    }


def export_model(model: ColumnCAE, card: dict, out: Path, check: bool = True) -> dict:
    """ONNX + card (with the shipped-model chip check of ``trainer.make_models``) + a .pt of the weights."""
    from . import export, make_models

    out = Path(out)
    export.export_onnx(model, out, export.metadata_from_card(card))
    if check:
        acc = make_models.measure_chip_accuracy(out)
        acc["bar"] = make_models.CHECK_BAR
        acc["passed"] = acc["accuracy"] >= make_models.CHECK_BAR
        card["chip_check"] = acc
        export.export_onnx(model, out, export.metadata_from_card(card))
    export.write_card(card, out.with_suffix(".json"))
    weights = REPO / "build" / "train" / f"{out.stem}.pt"
    weights.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.state_dict(), weights)
    return card


def main(argv: list[str] | None = None) -> int:
    d = Train1DConfig()
    p = argparse.ArgumentParser(prog="python -m trainer.nets1d",
                                description="Train the column-combining CAE (cae1d) on the paper's synthetic "
                                            "windows and export it to ONNX with a JSON card.",
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--exposure-us", type=float, default=d.exposure_us)
    p.add_argument("--pairs", type=int, default=d.pairs)
    p.add_argument("--epochs", type=int, default=d.epochs)
    p.add_argument("--patience", type=int, default=d.patience)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--snr-db", type=float, nargs=2, default=list(d.snr_db), metavar=("LO", "HI"))
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--threads", type=int, default=d.threads)
    p.add_argument("--max-minutes", type=float, default=None)
    p.add_argument("--init-from", default=None, metavar="PT",
                   help="start from these weights (build/train/cae1d_<exp>us.pt of a neighbouring exposure)")
    p.add_argument("--edge-fraction", type=float, default=d.edge_fraction,
                   help="share of training windows crossing a source edge (dark rows, loss masked)")
    p.add_argument("--out", default=None, help="default models/cae1d_<exp>us.onnx")
    a = p.parse_args(argv)
    cfg = Train1DConfig(exposure_us=a.exposure_us, pairs=a.pairs, epochs=a.epochs, patience=a.patience, lr=a.lr,
                        snr_db=(a.snr_db[0], a.snr_db[1]), seed=a.seed, threads=a.threads,
                        max_minutes=a.max_minutes, init_from=a.init_from, edge_fraction=a.edge_fraction)
    out = Path(a.out) if a.out else REPO / "models" / f"cae1d_{cfg.exposure_us:g}us.onnx"
    model, hist, best, best_epoch, stopped, secs = train_1d(cfg)
    argv_s = " ".join(sys.argv[1:] if argv is None else argv)
    card = make_card(model, cfg, hist, best, best_epoch, stopped, secs,
                     reproduce=f"python -m trainer.nets1d {argv_s}".strip())
    card = export_model(model, card, out)
    cc = card["chip_check"]
    print(f"[cae1d] wrote {out} (val mse {best:.5f}; chip check {cc['errors']}/{cc['chips']} errors at "
          f"{cc['snr_db']:g} dB)", file=sys.stderr)
    return 0 if cc["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
