"""Training, search and export of the scene-general CAE (``cae-general``, issue 12).

Data are generated afresh for every epoch (``trainer.general_data``: every window its own ESR,
rows per chip, SNR, background, fall-off, column gains; edge windows with the loss masked),
so the network never sees a window twice; the validation set is one fixed draw over the same
ranges.  Adam with a plateau schedule: the learning rate halves after ``plateau`` epochs without
a better validation MSE, and training stops once it has fallen below ``min_lr`` (the
validation curve is flat), or at ``max_minutes`` / ``max_epochs``.  A checkpoint is written
after every epoch (atomic) and ``--resume`` continues from it exactly (the data of epoch ``e``
depend only on the seed and ``e``).

    python -m trainer.general train --checkpoint build/general/cae-general.pt --resume \
        --max-minutes 60 --out build/general/cae-general.onnx
    python -m trainer.general hpo --storage sqlite:///build/hpo/general.db --trials 30
    python -m trainer.general export build/general/cae-general.pt build/general/cae-general.onnx

The shipped family (``models/cae-general-low``, ``-mid``, ``-high``: one ESR band each) is made by the
``reproduce`` commands of their cards (``make models``); a model exported into ``models/`` joins the
family the receiver chooses from (``receiver.equalizers.models.choose_general``), so the default
export goes to ``build/``.

The architecture search is Optuna's Hyperband over the column-combining layout (3 or 4
stages, filters and row kernels per stage, head kernel, learning rate); the resource is the
epoch (``hpo_epoch_windows`` fresh windows), the objective the validation MSE; layouts above
``max_macs`` multiply-accumulates per window are pruned at once (the default path must stay
>= 10x cheaper per frame than the paper's configuration).  The study lives in SQLite, so it
resumes and several machines can share it (same ``--storage`` URL, e.g. a shared
PostgreSQL/MySQL database, and ``--study``).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from receiver.equalizers import DEFAULT_CAE, FAST_CAE

from . import general_data as gdata
from .nets import general as gnets

DEFAULT_CKPT = "build/general/cae-general.pt"
DEFAULT_OUT = "build/general/cae-general.onnx"  # models/ holds the shipped family only
DEFAULT_STORAGE = "sqlite:///build/hpo/general.db"


@dataclass
class GeneralTrainConfig:
    arch: dict = field(default_factory=lambda: gnets.GeneralConfig().to_dict())
    ranges: dict = field(default_factory=lambda: gdata.SceneRanges().to_dict())
    epoch_windows: int = 16384
    val_windows: int = 4096
    batch_size: int = 64
    lr: float = 2e-3
    plateau: int = 3
    min_lr: float = 6e-5
    l2: float = 1e-7
    max_epochs: int = 2000
    max_minutes: float | None = None
    anneal_minutes: float = 0.0  # the last minutes of max_minutes: the learning rate halves after every epoch
    threads: int = 1
    seed: int = 0
    name: str = "cae-general"  # the card's name; its topology is cae-general unless --topology says another family
    init_from: str | None = None  # a checkpoint whose best weights start the training (a band's warm start)
    clip_grad: float = 0.0  # clip the gradient's norm to this (0: off); a recurrent block's training is steadier

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class GeneralResult:
    model: gnets.GeneralCAE
    config: GeneralTrainConfig
    history: list
    best_val: float
    best_epoch: int
    seconds: float
    stopped: str


def _epoch_seed(seed: int, epoch: int, chunk: int) -> int:
    return (seed * 1_000_003 + epoch) * 1009 + chunk


def validation_set(cfg: GeneralTrainConfig, ranges: gdata.SceneRanges | None = None):
    ranges = ranges or gdata.SceneRanges.from_dict(cfg.ranges)
    return gdata.generate(ranges, cfg.val_windows, seed=999_000_000 + cfg.seed)


@torch.no_grad()
def evaluate(model: torch.nn.Module, x: np.ndarray, y: np.ndarray, mask: np.ndarray,
             batch: int = 512) -> tuple[float, float]:
    """(masked MSE, masked row hard-decision error rate) of ``model`` on a set."""
    model.eval()
    se = err = 0.0
    for i in range(0, len(x), batch):
        out = model(torch.from_numpy(x[i : i + batch])).numpy()
        m = mask[i : i + batch]
        t = y[i : i + batch]
        se += float((((out - t) ** 2) * m).sum())
        err += float((((out > 0.5) != (t > 0.5)) * m).sum())
    tot = float(mask.sum())
    return se / tot, err / tot


def onnx_start(path: str | Path, arch: gnets.GeneralConfig) -> dict:
    """A warm start from a shipped model: its ONNX initializers as a state dict, checked to give the
    same output as the ONNX graph (onnxruntime) on random windows before it is used."""
    import onnx
    import onnxruntime as ort

    from .export import load_weights_into

    model = gnets.GeneralCAE(arch)
    try:
        load_weights_into(model, onnx.load(str(path)), path)
    except ValueError as e:
        raise SystemExit(f"{e} (architecture {arch.to_dict()})") from None
    x = np.random.default_rng(0).standard_normal((4, 2, gdata.ROWS, gdata.COLS)).astype(np.float32)
    x[:, 1] = 0.8
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ref = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    model.eval()
    with torch.no_grad():
        got = model(torch.from_numpy(x)).numpy()
    if not np.allclose(got, ref, atol=1e-4):
        raise SystemExit(f"{path}: its weights in this architecture do not reproduce its output "
                         f"(max difference {float(np.abs(got - ref).max()):.3g})")
    return {"arch": arch.to_dict(), "model": model.state_dict()}


def _onnx_start_of(path: str | Path, arch: gnets.GeneralConfig) -> dict:
    """A shipped model's weights for ``arch``: its own layout, or that layout without the recurrent block,
    which then starts as the identity."""
    import onnx

    has_rnn = any(n.op_type == "GRU" for n in onnx.load(str(path)).graph.node)
    return onnx_start(path, arch if has_rnn else replace(arch, recurrent=0))


def _save(path: Path, state: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def train(cfg: GeneralTrainConfig, checkpoint: str | Path | None = None, resume: bool = False,
          log=print, on_epoch=None, val=None) -> GeneralResult:
    """Train (or resume) a general CAE; ``on_epoch(epoch, val_mse)`` may raise to stop (Optuna pruning)."""
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    ranges = gdata.SceneRanges.from_dict(cfg.ranges)
    arch = gnets.GeneralConfig.from_dict(cfg.arch)
    model = gnets.GeneralCAE(arch)
    if cfg.init_from:
        shipped = str(cfg.init_from).endswith(".onnx")
        src = (_onnx_start_of(cfg.init_from, arch) if shipped
               else torch.load(cfg.init_from, map_location="cpu", weights_only=False))
        ad = arch.to_dict()
        no_rnn = {k: v for k, v in ad.items() if k != "recurrent"}
        base = {k: v for k, v in no_rnn.items() if k not in ("chain_dilations", "chain_width")}
        if src.get("arch") not in (ad, no_rnn, base):
            raise SystemExit(f"{cfg.init_from}: checkpoint is of another architecture ({src.get('arch')})")
        missing, unexpected = model.load_state_dict(src.get("best_state") or src["model"], strict=False)
        if unexpected or any(not k.startswith(("chain.", "rnn.", "rnn_out.")) for k in missing):
            raise SystemExit(f"{cfg.init_from}: weights do not fit ({missing} missing, {unexpected} unexpected)")
        log(f"[general] weights from {cfg.init_from} "
            + ("(a shipped model)" if shipped else f"(its best epoch {src.get('best_epoch', -1) + 1})")
            + (f"; the new blocks ({', '.join(sorted({k.split('.')[0] for k in missing}))}) start as the identity"
               if missing else ""))
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    ckpt = Path(checkpoint) if checkpoint else None
    history: list[dict] = []
    best_val, best_epoch, best_state, bad, lr = float("inf"), -1, None, 0, cfg.lr
    start_epoch, seconds = 0, 0.0
    if resume and ckpt is not None and ckpt.is_file():
        st = torch.load(ckpt, map_location="cpu", weights_only=False)
        if st.get("arch") != arch.to_dict():
            raise SystemExit(f"{ckpt}: checkpoint is of another architecture ({st.get('arch')}); not resuming")
        model.load_state_dict(st["model"])
        opt.load_state_dict(st["optimizer"])
        history, best_val, best_epoch = st["history"], st["best_val"], st["best_epoch"]
        best_state, bad, lr = st["best_state"], st["bad_epochs"], st["lr"]
        start_epoch, seconds = st["epoch"] + 1, st["seconds"]
        spent = cfg.max_minutes is not None and seconds > 60 * cfg.max_minutes  # a larger budget continues it
        if st.get("finished") or spent:
            log(f"[general] {ckpt}: already finished ({st.get('stopped')}); exporting its best weights")
            model.load_state_dict(best_state)
            return GeneralResult(model, cfg, history, best_val, best_epoch, seconds, st.get("stopped", ""))
        log(f"[general] resumed {ckpt} at epoch {start_epoch} (best val mse {best_val:.5f}, lr {lr:.2e})")
    xv, yv, mv = val if val is not None else validation_set(cfg, ranges)
    params = gnets.count_params(model)
    log(f"[general] {arch.name} {arch.to_dict()}: {params} parameters, {gnets.macs_per_window(arch)} MACs/window; "
        f"{cfg.epoch_windows} fresh windows per epoch, {len(xv)} validation windows")
    stopped = "max epochs"
    t_start = time.time() - seconds
    chunk = 2048
    for epoch in range(start_epoch, cfg.max_epochs):
        t0 = time.time()
        for g in opt.param_groups:
            g["lr"] = lr
        model.train()
        run, seen = 0.0, 0
        for c in range(0, cfg.epoch_windows, chunk):
            n = min(chunk, cfg.epoch_windows - c)
            x, y, m = gdata.generate(ranges, n, seed=_epoch_seed(cfg.seed, epoch, c // chunk))
            order = np.random.default_rng(_epoch_seed(cfg.seed, epoch, c // chunk) + 7).permutation(n)
            for i in range(0, n, cfg.batch_size):
                idx = order[i : i + cfg.batch_size]
                xb, yb, mb = (torch.from_numpy(a[idx]) for a in (x, y, m))
                out = model(xb)
                mse = (((out - yb) ** 2) * mb).sum() / mb.sum()
                loss = mse
                if cfg.l2:
                    loss = loss + cfg.l2 * sum((p * p).sum() for p in model.parameters() if p.ndim > 1)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.clip_grad:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_grad)
                opt.step()
                run += float(mse.detach()) * len(idx)
                seen += len(idx)
        vmse, verr = evaluate(model, xv, yv, mv)
        if not np.isfinite(vmse):
            raise SystemExit(f"[general] validation MSE is {vmse} at epoch {epoch}: training diverged")
        improved = vmse < best_val - 1e-6
        if improved:
            best_val, best_epoch, bad = vmse, epoch, 0
            best_state = copy.deepcopy(model.state_dict())
        else:
            bad += 1
        seconds = time.time() - t_start
        history.append({"epoch": epoch, "train_loss": run / max(seen, 1), "val_loss": vmse, "val_row_error": verr,
                        "lr": lr, "seconds": round(seconds, 1)})
        log(f"[general] epoch {epoch:4d}  train mse {run / max(seen, 1):.5f}  val mse {vmse:.5f}  "
            f"val row errors {verr:.4f}  lr {lr:.2e}  {time.time() - t0:.1f} s{'  *best' if improved else ''}")
        annealing = bool(cfg.max_minutes and cfg.anneal_minutes
                         and seconds > 60 * (cfg.max_minutes - cfg.anneal_minutes))
        if bad >= cfg.plateau or (annealing and lr * 0.5 >= cfg.min_lr):
            lr, bad = lr * 0.5, 0
        finished = lr < cfg.min_lr
        over = cfg.max_minutes is not None and seconds > 60 * cfg.max_minutes
        if finished:
            stopped = f"converged: the learning rate fell below {cfg.min_lr:g} (no better validation MSE for " \
                      f"{cfg.plateau} epochs at each of its halvings)"
        elif over:
            stopped = f"time budget ({cfg.max_minutes:g} minutes)"
        if ckpt is not None:
            _save(ckpt, {"format": "occ-general-checkpoint/1", "config": cfg.to_dict(), "arch": arch.to_dict(),
                         "epoch": epoch, "model": model.state_dict(), "optimizer": opt.state_dict(),
                         "history": history, "best_val": best_val, "best_epoch": best_epoch,
                         "best_state": best_state, "bad_epochs": bad, "lr": lr, "seconds": seconds,
                         "finished": finished, "stopped": stopped if (finished or over) else ""})
        if on_epoch is not None:
            on_epoch(epoch, vmse)
        if finished or over:
            break
    if best_state is not None:
        model.load_state_dict(best_state)
    model.eval()
    return GeneralResult(model, cfg, history, best_val, best_epoch, seconds, stopped)


def load_checkpoint(path: str | Path) -> GeneralResult:
    st = torch.load(path, map_location="cpu", weights_only=False)
    cfg = GeneralTrainConfig(**st["config"])
    model = gnets.GeneralCAE(gnets.GeneralConfig.from_dict(st["arch"]))
    model.load_state_dict(st["best_state"] or st["model"])
    model.eval()
    return GeneralResult(model, cfg, st["history"], st["best_val"], st["best_epoch"], st["seconds"],
                         st.get("stopped") or "interrupted (exported from the last checkpoint)")


# -- chip check ------------------------------------------------------------------
CHECK_SNR_DB = 30.0
CHECK_WINDOWS = 1500
CHECK_BAR = 0.999


def chip_check(run, esr: tuple[float, float], rows_per_chip: tuple[float, float], snr_db: float = CHECK_SNR_DB,
               windows: int = CHECK_WINDOWS, seed: int = 123) -> dict:
    """Hard chip decisions of ``run`` ((N, 2, 256, 16) -> (N, 1, 256, 1)) on fresh windows at ``snr_db``
    (camera domain) over the given ranges: each chip decided from the mean output over the rows whose
    exposure starts in its central half, chips wholly inside the window, no edge windows, true ESR
    declared."""
    r = gdata.SceneRanges(esr=tuple(esr), rows_per_chip=tuple(rows_per_chip), snr_db=(snr_db, snr_db),
                          jitter_share=0.0, edge_fraction=0.0)
    x, y, _, meta = gdata.generate(r, windows, seed=seed, return_meta=True)
    # windows on a Manchester null (an exposure of k >= 2 whole bits, receiver.phy.exposure.manchester_null)
    # are not counted: there the rows carry only bit differences, no band is validated, the receiver warns
    # and auto does not choose a network; how the model does there is measured apart (docs/training.md)
    from receiver.phy.exposure import manchester_null

    off_null = np.array([manchester_null(float(e)) is None for e in meta["esr"]])
    n_null = int((~off_null).sum())
    if n_null:
        x, y = x[off_null], y[off_null]
        meta = {k: v[off_null] for k, v in meta.items()}
    out = np.concatenate([run(x[i : i + 256]) for i in range(0, len(x), 256)])[:, 0, :, 0].astype(np.float64)
    t = meta["chip_time"]
    k = np.floor(t).astype(np.int64)
    k -= k[:, :1]
    frac = t - np.floor(t)
    central = (frac >= 0.25) & (frac < 0.75)
    n_k = int(k.max()) + 1
    b = np.broadcast_to(np.arange(len(x))[:, None], k.shape)
    sums = np.zeros((len(x), n_k))
    cnt = np.zeros((len(x), n_k))
    truth = np.zeros((len(x), n_k))
    np.add.at(sums, (b[central], k[central]), out[central])
    np.add.at(cnt, (b[central], k[central]), 1.0)
    truth[b, k] = y[:, 0, :, 0]
    inside = np.zeros((len(x), n_k), bool)
    inside[:, 1:-1] = True  # the first and last chip may be cut by the window's ends
    keep = inside & (cnt > 0)
    wrong = ((sums[keep] / cnt[keep]) > 0.5) != (truth[keep] > 0.5)
    chips = int(keep.sum())
    errors = int(wrong.sum())
    acc = 1.0 - errors / max(chips, 1)
    out = {"snr_db": snr_db, "esr": list(esr), "rows_per_chip": list(rows_per_chip), "windows": windows,
           "chips": chips, "errors": errors, "accuracy": round(acc, 6), "bar": CHECK_BAR,
           "passed": bool(acc >= CHECK_BAR)}
    if n_null:
        out["null_windows_excluded"] = n_null
    return out


# -- export ------------------------------------------------------------------
NOMINAL_EXPOSURE_US = 444.0  # the metadata's nominal scene (the paper's); the model serves the ranges below
SYMBOL_US = 94.5


def general_section(cfg: GeneralTrainConfig, validated: dict | None = None) -> dict:
    """What the receiver reads to resample and condition (and to warn or refuse)."""
    r = gdata.SceneRanges.from_dict(cfg.ranges)
    val = validated or {"esr": list(r.esr), "rows_per_chip": list(r.rows_per_chip)}
    return {
        "canonical_rows_per_chip": r.canonical,
        "conditioning": "log10_esr",
        "trained": {"esr": list(r.esr), "rows_per_chip": list(r.rows_per_chip)},
        "validated": val,
    }


def make_card(res: GeneralResult, reproduce: str, validated: dict | None = None, extra: dict | None = None) -> dict:
    import datetime as _dt

    from . import config as _config  # machine_description lives there since main's trainer stack

    cfg, model = res.config, res.model
    r = gdata.SceneRanges.from_dict(cfg.ranges)
    hist = res.history
    card = {
        "format": "occ-rx-model/1",
        "name": cfg.name,
        "topology": DEFAULT_CAE,  # or another family, by the card's extra (--topology)
        "architecture": model.cfg.to_dict() | {"layout": gnets.layout(model.cfg)},
        "params": gnets.count_params(model),
        "macs_per_window": gnets.macs_per_window(model.cfg),
        "version": _dt.date.today().isoformat(),
        "scene": {"exposure_us": NOMINAL_EXPOSURE_US, "row_period_us": round(SYMBOL_US / r.canonical, 4),
                  "symbol_us": SYMBOL_US, "esr": round(NOMINAL_EXPOSURE_US / SYMBOL_US, 4),
                  "window": list(gnets.WINDOW), "note": "nominal only: the model serves the ranges in 'general'"},
        "general": general_section(cfg, validated),
        "input": ("(N,2,256,16) float32: plane 0 the ROI resampled to "
                  f"{r.canonical:g} rows per chip (receiver.frontend.resample), z-scored per window; "
                  "plane 1 constant log10(ESR) of the declared exposure"),
        "output": "(N,1,256,1): sigmoid chip level at the start of each canonical row's exposure",
        "data": {"generator": "trainer.general_data (receiver.phy exposure integral at the true row grid, "
                              "receiver.frontend.resample to the canonical grid)",
                 "ranges": cfg.ranges, "windows_per_epoch": cfg.epoch_windows, "fresh_each_epoch": True,
                 "windows_seen": cfg.epoch_windows * len(hist), "validation_windows": cfg.val_windows,
                 "snr_db": list(r.snr_db), "snr_domain": "camera", "seed": cfg.seed},
        "training": {"optimizer": "Adam", "lr": cfg.lr, "schedule": f"halve after {cfg.plateau} epochs without a "
                     f"better validation MSE; stop below {cfg.min_lr:g}" + (
                         f"; in the last {cfg.anneal_minutes:g} of {cfg.max_minutes:g} minutes halve after every "
                         "epoch" if cfg.anneal_minutes else ""), "batch_size": cfg.batch_size,
                     "loss": "MSE on the lit rows (edge windows masked) + L2 weight penalty", "l2": cfg.l2,
                     **({"gradient_norm_clip": cfg.clip_grad} if cfg.clip_grad else {}),
                     "epochs_run": len(hist), "best_epoch": res.best_epoch + 1, "stopped": res.stopped,
                     "seconds": round(res.seconds, 1), "machine": _config.machine_description(),
                     "threads": cfg.threads,
                     "validation_curve": [[h["epoch"] + 1, round(h["val_loss"], 6)] for h in hist],
                     "history": hist},
        "train_loss": hist[-1]["train_loss"] if hist else None,
        "val_loss": res.best_val,
        "reproduce": reproduce,
    }
    if extra:
        card.update(extra)
    return card


def export(res: GeneralResult, out: str | Path, reproduce: str, validated: dict | None = None,
           extra: dict | None = None) -> dict:
    from . import export as _export

    out = Path(out)
    card = make_card(res, reproduce, validated, extra)
    card["graph_layout"] = GRAPH_LAYOUT
    meta = {
        "format": card["format"], "exposure_us": card["scene"]["exposure_us"],
        "row_period_us": card["scene"]["row_period_us"], "symbol_us": card["scene"]["symbol_us"],
        "esr": card["scene"]["esr"], "topology": card["topology"], "train_snr_db": card["data"]["snr_db"],
        "snr_domain": "camera", "val_loss": card["val_loss"], "params": card["params"],
        "version": card["version"], "input": card["input"], "general": json.dumps(card["general"]),
        "card": json.dumps(card, sort_keys=True),
    }
    _export.export_onnx(res.model, out, meta)
    from receiver.equalizers.models import load_onnx

    onnx_model = load_onnx(out)
    g = card["general"]["validated"]
    card["chip_check"] = chip_check(onnx_model.run, g["esr"], g["rows_per_chip"])
    meta["card"] = json.dumps(card, sort_keys=True)
    _export.export_onnx(res.model, out, meta)  # the embedded card carries the check too
    _export.write_card(card, out.with_suffix(".json"))
    return card


GRAPH_LAYOUT = ("windows side by side, columns as the first convolution's channels "
                "(trainer.nets.general.SideBySide): the same function as the trained network, one onnxruntime "
                "call per layer for all of a frame's windows")


def relayout(path: str | Path, windows: int = 5, seed: int = 0) -> float:
    """Export a shipped general model again in this trainer's graph layout (:data:`GRAPH_LAYOUT`), with the
    same weights and metadata; its card (file and embedded copy) records the layout.  Refuses, leaving the
    file as it was, unless onnxruntime gives the same output as before (atol 1e-5) on ``windows`` random
    windows at three ESRs.  Returns the largest difference."""
    import onnx
    import onnxruntime as ort

    from . import export as _export

    path = Path(path)
    meta = {m.key: m.value for m in onnx.load(str(path)).metadata_props}
    if "general" not in meta:
        raise SystemExit(f"{path}: not a scene-general model (no 'general' in its metadata)")
    arch = gnets.GeneralConfig.from_dict(json.loads(path.with_suffix(".json").read_text())["architecture"])
    model = gnets.GeneralCAE(arch)
    model.load_state_dict(onnx_start(path, arch)["model"])
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((3 * windows, 2, gdata.ROWS, gdata.COLS)).astype(np.float32)
    x[:, 1] = np.repeat(np.log10([1.0, 4.0, 8.0]), windows)[:, None, None]

    def outputs(model_path: Path) -> np.ndarray:
        sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
        return np.concatenate([sess.run(None, {"input": x[i : i + windows]})[0] for i in range(0, len(x), windows)])

    before = outputs(path)
    tmp = path.with_name(path.stem + ".relayout.onnx")
    _export.export_onnx(model, tmp, meta)
    diff = float(np.abs(outputs(tmp) - before).max())
    if not diff <= 1e-5:
        tmp.unlink()
        raise SystemExit(f"{path}: the new layout's output differs by {diff:.3g}; the model is left as it was")
    os.replace(tmp, path)
    annotate(path, "graph_layout", GRAPH_LAYOUT)
    return diff


def _rewrite_card(src: Path, dst: Path, edit, metadata: dict[str, str] | None = None, general: bool = False) -> None:
    """Write ``src``'s graph and weights unchanged to ``dst`` (atomically; ``dst`` may be ``src``) with its card
    changed by ``edit(card)``, in the JSON file and in the copy embedded in the ONNX metadata alike, and the
    other ``metadata`` keys given set; the card file goes beside ``dst``.  ``general``: refuse a model that is
    not scene-general."""
    import onnx

    from . import export as _export

    proto = onnx.load(str(src))
    entries = {m.key: m for m in proto.metadata_props}
    if "card" not in entries:
        raise SystemExit(f"{src}: has no embedded card (not a model this trainer exported)")
    if general and "general" not in entries:
        raise SystemExit(f"{src}: not a scene-general model (no 'general' in its metadata)")
    embedded = json.loads(entries["card"].value)
    card = json.loads(src.with_suffix(".json").read_text())
    edit(embedded)
    edit(card)
    entries["card"].value = json.dumps(embedded, sort_keys=True)
    for key, value in (metadata or {}).items():
        entries[key].value = value
    tmp = dst.with_name(dst.stem + ".rewrite.onnx")
    onnx.save(proto, str(tmp))
    os.replace(tmp, dst)
    _export.write_card(card, dst.with_suffix(".json"))


def annotate(path: str | Path, key: str, text: str) -> None:
    """Set ``key`` of a shipped model's card to ``text``, in its JSON file and in the copy embedded in the
    ONNX metadata alike; the graph and weights are not touched.  For what was learnt about a model after
    its export (a re-measured validity, a waiver's figures), with the date in the text."""
    path = Path(path)
    _rewrite_card(path, path, lambda card: card.__setitem__(key, text))


#: the scene-general families a model can join: the topologies of the receiver's ``cae`` and ``cae-fast``
TOPOLOGIES = (DEFAULT_CAE, FAST_CAE)


def retag(src: str | Path, dst: str | Path, name: str, topology: str, reproduce: str, note: str | None = None) -> None:
    """Write a shipped general model's graph and weights unchanged to ``dst`` under another card name and
    topology (the family the receiver's equalizer name selects), with the command that makes it from scratch;
    the card (file and embedded copy) and the ``topology`` metadata change, nothing else.  ``note`` says where
    the weights came from (the card's ``retagged``)."""
    src, dst = Path(src), Path(dst)
    if topology not in TOPOLOGIES:
        raise SystemExit(f"--topology {topology}: one of {', '.join(TOPOLOGIES)}")

    def edit(card: dict) -> None:
        card["name"], card["topology"], card["reproduce"] = name, topology, reproduce
        if note:
            card["retagged"] = note

    _rewrite_card(src, dst, edit, {"topology": topology}, general=True)


# -- int8 ------------------------------------------------------------------------
def quantize(src: str | Path, dst: str | Path, n_calib: int = 512, seed: int = 2024) -> dict:
    """Static int8 (QDQ, per-channel weights; ``trainer.quantize``) of a general model, calibrated on windows
    of its own generator over the training ranges (edge windows included); the card records the chip
    check of both models on the same windows."""
    from receiver.equalizers.models import load_onnx

    from . import export as _export
    from . import int8 as _q

    src, dst = Path(src), Path(dst)
    float_card = json.loads(src.with_suffix(".json").read_text())
    cfg_ranges = gdata.SceneRanges.from_dict(float_card["data"]["ranges"])
    windows = gdata.generate(cfg_ranges, n_calib, seed=seed)[0]
    t0 = time.time()
    _q.quantize_file(src, dst, windows=windows)
    g = float_card["general"]["validated"]
    fm, qm = load_onnx(src), load_onnx(dst)
    card = dict(float_card)
    card["name"] = card["topology"] = "cae-general-int8"
    card["quantization"] = {"format": "QDQ", "weights": _q.weights_note(), "activations": "int8 per tensor",
                            "calibration": "MinMax", "calibration_windows": n_calib, "calibration_seed": seed,
                            "calibration_data": "trainer.general_data over the training ranges (edge windows "
                                                "included)", "float_model": src.name,
                            "seconds": round(time.time() - t0, 1),
                            "float_chip_check": chip_check(fm.run, g["esr"], g["rows_per_chip"])}
    card["chip_check"] = chip_check(qm.run, g["esr"], g["rows_per_chip"])
    card["reproduce"] = f"python -m trainer.general quantize {src} {dst}"
    _export.write_card(card, dst.with_suffix(".json"))
    return card


# -- architecture search -------------------------------------------------------
#: the chain block's choices, in whole bits (10 canonical rows a bit at 5 rows a chip): none, the shipped 2/3/4
#: bits (the nulls at ESR 4 / 6 / 8), those with one bit added, and 2/4 only
CHAIN_BITS = {"none": (), "2-3-4": (2, 3, 4), "1-2-3-4": (1, 2, 3, 4), "2-4": (2, 4)}


#: the recurrent block's choices: GRU units a direction at the bottleneck (0: none)
RECURRENT_UNITS = [0, 16, 32, 48]


def suggest(trial, chain: bool = True, recurrent: bool = False) -> tuple[gnets.GeneralConfig, float]:
    """A layout from the search space; ``chain=False``: the first study's space (no chain block);
    ``recurrent``: the bottleneck's GRU too (``RECURRENT_UNITS``)."""
    n = trial.suggest_int("stages", 3, 4)
    filters = tuple(trial.suggest_categorical(f"filters_{i}", [8, 16, 24, 32, 48]) for i in range(n))
    kernels = tuple(trial.suggest_categorical(f"kernel_{i}", [3, 5, 7, 9, 11]) for i in range(n))
    out_k = trial.suggest_categorical("out_kernel", [3, 5, 7])
    lr = trial.suggest_categorical("lr", [1e-3, 2e-3, 4e-3])
    dil: tuple[int, ...] = ()
    width = 16
    if chain:
        rows_per_bit = int(round(2 * gdata.SceneRanges().canonical))
        dil = tuple(b * rows_per_bit for b in CHAIN_BITS[trial.suggest_categorical("chain", list(CHAIN_BITS))])
        if dil:
            width = trial.suggest_categorical("chain_width", [8, 16])
    units = trial.suggest_categorical("recurrent", RECURRENT_UNITS) if recurrent else 0
    return gnets.GeneralConfig(filters, kernels, out_k, chain_dilations=dil, chain_width=width,
                               recurrent=units), lr


#: session 2's banded layout (cae-general-high's; cae-general-mid's until the chain search replaced it), queued as
#: a chain study's first trial so that every other trial is compared with it on the same budget
SHIPPED_TRIAL = {"stages": 4, "filters_0": 16, "filters_1": 32, "filters_2": 32, "filters_3": 32,
                 "kernel_0": 9, "kernel_1": 7, "kernel_2": 5, "kernel_3": 5, "out_kernel": 5, "lr": 2e-3,
                 "chain": "2-3-4", "chain_width": 16}

#: the shipped recurrent layout, queued as a recurrent study's first trial: since session 18 that of all three members
#: (trial 12 of the study cae-general-rnn-high); session 16's recurrent -mid before it (the chain study's trial 41,
#: its chain block replaced by a 32-unit GRU by hand) was {"filters": 16/8/32, "kernel": 3/7/3, "out_kernel": 3,
#: "lr": 4e-3, "chain": "none", "recurrent": 32}
RECURRENT_TRIAL = {"stages": 3, "filters_0": 8, "filters_1": 32, "filters_2": 24, "kernel_0": 3, "kernel_1": 5,
                   "kernel_2": 11, "out_kernel": 5, "lr": 2e-3, "chain": "2-4", "chain_width": 16, "recurrent": 32}


def run_search(trials: int, storage: str | None = DEFAULT_STORAGE, study: str = "cae-general",
               max_epochs: int = 9, epoch_windows: int = 4096, val_windows: int = 2048, seed: int = 0,
               max_macs: int = 4_000_000, timeout_s: float | None = None, log=print,
               ranges: gdata.SceneRanges | None = None, chain: bool = False, recurrent: bool = False):
    """Run (or continue) a study.  ``chain``: the space with the chain block, the shipped layout queued first;
    ``recurrent``: the space with the chain block and the GRU, the shipped recurrent ``-mid`` queued first;
    ``ranges``: the scenes the windows come from (default the base model's)."""
    chain = chain or recurrent
    import optuna

    if storage and storage.startswith("sqlite:///"):
        Path(storage[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    base = GeneralTrainConfig(epoch_windows=epoch_windows, val_windows=val_windows, seed=seed,
                              max_epochs=max_epochs, plateau=max_epochs, min_lr=0.0,
                              ranges=(ranges or gdata.SceneRanges()).to_dict())
    val = validation_set(base)

    def objective(trial):
        arch, lr = suggest(trial, chain, recurrent)
        macs = gnets.macs_per_window(arch)
        trial.set_user_attr("macs_per_window", macs)
        trial.set_user_attr("params", gnets.count_params(gnets.GeneralCAE(arch)))
        if macs > max_macs:
            raise optuna.TrialPruned(f"{macs} MACs per window > {max_macs}")
        cfg = GeneralTrainConfig(**(base.to_dict() | {"arch": arch.to_dict(), "lr": lr}))

        def report(epoch, v):
            trial.report(v, epoch + 1)
            if trial.should_prune():
                log(f"[hpo] trial {trial.number}: {arch.to_dict()} lr {lr}: pruned at epoch {epoch + 1} "
                    f"(val mse {v:.5f}), {macs} MACs")
                raise optuna.TrialPruned(f"pruned at epoch {epoch + 1} (val mse {v:.5f})")

        t0 = time.time()
        res = train(cfg, log=lambda s: None, on_epoch=report, val=val)
        trial.set_user_attr("seconds", round(time.time() - t0, 1))
        log(f"[hpo] trial {trial.number}: {arch.to_dict()} lr {lr}: val mse {res.best_val:.5f}, {macs} MACs, "
            f"{time.time() - t0:.0f} s")
        return res.best_val

    pruner = optuna.pruners.HyperbandPruner(min_resource=1, max_resource=max_epochs, reduction_factor=3)
    st = optuna.create_study(study_name=study, storage=storage, direction="minimize", pruner=pruner,
                             sampler=optuna.samplers.TPESampler(seed=seed), load_if_exists=True)
    if chain and not st.trials:
        st.enqueue_trial(RECURRENT_TRIAL if recurrent else SHIPPED_TRIAL)
    st.optimize(objective, n_trials=trials, timeout=timeout_s)
    return st


def cheapest_near_best(study, tolerance: float = 0.02):
    """The complete trial with the fewest MACs whose validation MSE is within ``tolerance`` (relative) of the
    best one's: the search's choice when cost matters as much as accuracy (None: no trial is complete)."""
    done = [t for t in study.trials if t.state.name == "COMPLETE" and t.value is not None]
    if not done:
        return None
    best = min(t.value for t in done)
    near = [t for t in done if t.value <= best * (1 + tolerance)]
    return min(near, key=lambda t: (t.user_attrs.get("macs_per_window", 0), t.value))


# -- command line ----------------------------------------------------------------
def _card_extra(a) -> dict | None:
    """What ``train``/``export`` add to the card: a chip-check waiver, the architecture search's record."""
    extra = {}
    if a.chip_waiver:
        extra["chip_check_waiver"] = a.chip_waiver
    if a.architecture_search:
        extra["architecture_search"] = json.loads(a.architecture_search)
    if getattr(a, "topology", None) and a.topology != DEFAULT_CAE:
        extra["topology"] = a.topology  # the receiver's equalizer name picks its family by topology
    return extra or None


def _logger(path: str | None):
    fh = open(path, "a", buffering=1) if path else None

    def log(msg: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {msg}"
        print(line, flush=True)
        if fh:
            fh.write(line + "\n")

    return log


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.general", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train", help="train (or resume) the general CAE, then export it")
    d = GeneralTrainConfig()
    t.add_argument("--checkpoint", default=DEFAULT_CKPT)
    t.add_argument("--resume", action="store_true")
    t.add_argument("--out", default=DEFAULT_OUT, help="ONNX file to export to ('' to skip)")
    t.add_argument("--arch", default=None, help="JSON architecture (general_nets.GeneralConfig fields)")
    t.add_argument("--epoch-windows", type=int, default=d.epoch_windows)
    t.add_argument("--val-windows", type=int, default=d.val_windows)
    t.add_argument("--batch-size", type=int, default=d.batch_size)
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--plateau", type=int, default=d.plateau)
    t.add_argument("--min-lr", type=float, default=d.min_lr)
    t.add_argument("--max-epochs", type=int, default=d.max_epochs)
    t.add_argument("--max-minutes", type=float, default=None)
    t.add_argument("--anneal-minutes", type=float, default=0.0,
                   help="in the last this many minutes of --max-minutes, halve the learning rate after every epoch")
    t.add_argument("--clip-grad", type=float, default=d.clip_grad, metavar="NORM",
                   help="clip the gradient's norm (default off)")
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--blind", action="store_true", help="no ESR conditioning (for comparison)")
    r0 = gdata.SceneRanges()
    t.add_argument("--esr", type=float, nargs=2, default=list(r0.esr), metavar=("LO", "HI"),
                   help="training ESR range, log-uniform (default %(default)s)")
    t.add_argument("--rows-per-chip", type=float, nargs=2, default=list(r0.rows_per_chip), metavar=("LO", "HI"),
                   help="training rows per chip, uniform (default %(default)s)")
    t.add_argument("--snr", type=float, nargs=2, default=list(r0.snr_db), metavar=("LO", "HI"),
                   help="training camera-domain SNR in dB, uniform (default %(default)s)")
    t.add_argument("--esr-jitter", type=float, default=r0.esr_jitter,
                   help="declared ESR off by up to this fraction on half the windows (default %(default)s)")
    t.add_argument("--column-blur", type=float, default=r0.column_blur, metavar="SHARE",
                   help="share of windows with column-correlated noise (a demosaic's; default %(default)s)")
    t.add_argument("--name", default="cae-general", help="the card's name (a band of the family: cae-general-high)")
    t.add_argument("--topology", default=DEFAULT_CAE, choices=TOPOLOGIES,
                   help="the family the model joins: cae-general (the receiver's cae) or cae-general-fast "
                        "(cae-fast, the convolution-only members; default %(default)s)")
    t.add_argument("--init-from", default=None,
                   help="start from this checkpoint's best weights, or a shipped model's (.onnx), same architecture")
    t.add_argument("--chip-waiver", default=None,
                   help="why the exported model ships although its chip check is below the bar (in the card)")
    t.add_argument("--log", default=None, help="append the log to this file too")
    t.add_argument("--architecture-search", default=None, metavar="JSON",
                   help="where the layout came from (the Optuna study, storage and trial), recorded in the card")
    t.add_argument("--validated", default=None,
                   help="JSON {\"esr\": [lo, hi], \"rows_per_chip\": [lo, hi]}: the measured range for the card")
    h = sub.add_parser("hpo", help="Optuna Hyperband architecture search (resumable SQLite study)")
    h.add_argument("--storage", default=DEFAULT_STORAGE)
    h.add_argument("--study", default="cae-general")
    h.add_argument("--trials", type=int, default=30)
    h.add_argument("--max-epochs", type=int, default=9)
    h.add_argument("--epoch-windows", type=int, default=4096)
    h.add_argument("--timeout-s", type=float, default=None)
    h.add_argument("--threads", type=int, default=1)
    h.add_argument("--max-macs", type=int, default=4_000_000, help="prune layouts above this many MACs a window")
    h.add_argument("--chain", action="store_true",
                   help="search the chain block too (dilations in whole bits, width); the shipped layout runs first")
    h.add_argument("--recurrent", action="store_true",
                   help="search the chain block and the bottleneck's GRU (units %s); the recurrent -mid runs first"
                        % RECURRENT_UNITS)
    h.add_argument("--esr", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="the windows' ESR range (default the base model's, %s)" % list(gdata.SceneRanges().esr))
    h.add_argument("--snr", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="the windows' SNR range in dB (default the base model's, %s)" % list(gdata.SceneRanges().snr_db))
    h.add_argument("--esr-jitter", type=float, default=None, help="declared-ESR error (default the base model's)")
    h.add_argument("--log", default=None)
    q = sub.add_parser("quantize", help="static int8 version of an exported general model")
    q.add_argument("src")
    q.add_argument("dst")
    r = sub.add_parser("relayout", help="export shipped general models again in the current graph layout "
                                         "(same weights and card; checked to give the same output)")
    r.add_argument("models", nargs="+")
    n = sub.add_parser("annotate", help="set one key of a shipped model's card (file and embedded copy)")
    n.add_argument("model")
    n.add_argument("key")
    n.add_argument("text")
    e = sub.add_parser("export", help="export a checkpoint's best weights")
    e.add_argument("checkpoint")
    e.add_argument("out")
    e.add_argument("--validated", default=None, help="JSON {\"esr\": [lo, hi], \"rows_per_chip\": [lo, hi]}")
    e.add_argument("--reproduce", default=None, help="the command recorded in the card")
    e.add_argument("--chip-waiver", default=None,
                   help="why the model ships although its chip check is below the bar (recorded in the card; "
                        "trainer.reproduce then reports the shortfall instead of failing)")
    e.add_argument("--architecture-search", default=None, metavar="JSON",
                   help="where the layout came from (the Optuna study, storage and trial), recorded in the card")
    e.add_argument("--topology", default=DEFAULT_CAE, choices=TOPOLOGIES,
                   help="the family the model joins (default %(default)s)")
    g = sub.add_parser("retag", help="copy a shipped general model into another family (new name, topology and "
                                     "reproduce command; same graph and weights)")
    g.add_argument("src")
    g.add_argument("dst")
    g.add_argument("--name", required=True, help="the copy's card name (e.g. cae-fast-low)")
    g.add_argument("--topology", required=True, choices=TOPOLOGIES)
    g.add_argument("--reproduce", required=True, help="the command that makes the copy from scratch")
    g.add_argument("--note", default=None, help="where the weights came from, recorded in the card as 'retagged'")
    a = p.parse_args(argv)
    if a.cmd == "train":
        log = _logger(a.log)
        arch = gnets.GeneralConfig.from_dict(json.loads(a.arch)) if a.arch else gnets.GeneralConfig()
        if a.blind:
            arch = gnets.GeneralConfig(arch.filters, arch.kernels, arch.out_kernel, arch.film_hidden, False,
                                       "cae-general-blind")
        cfg = GeneralTrainConfig(arch=arch.to_dict(), epoch_windows=a.epoch_windows, val_windows=a.val_windows,
                                 batch_size=a.batch_size, lr=a.lr, plateau=a.plateau, min_lr=a.min_lr,
                                 max_epochs=a.max_epochs, max_minutes=a.max_minutes, anneal_minutes=a.anneal_minutes,
                                 threads=a.threads, seed=a.seed, name=a.name, init_from=a.init_from, clip_grad=a.clip_grad,
                                 ranges=gdata.SceneRanges(esr=tuple(a.esr), rows_per_chip=tuple(a.rows_per_chip),
                                                          snr_db=tuple(a.snr), esr_jitter=a.esr_jitter,
                                                          column_blur=a.column_blur).to_dict())
        for what, (lo, hi) in (("--esr", a.esr), ("--rows-per-chip", a.rows_per_chip), ("--snr", a.snr)):
            if not lo < hi or (what != "--snr" and lo <= 0):
                p.error(f"{what} {lo:g} {hi:g}: need 0 < LO < HI" if what != "--snr" else f"{what}: need LO < HI")
        res = train(cfg, a.checkpoint, a.resume, log=log)
        if a.out:
            cmd = "python -m trainer.general " + " ".join(argv if argv is not None else sys.argv[1:])
            card = export(res, a.out, cmd, json.loads(a.validated) if a.validated else None,
                          _card_extra(a))
            log(f"[general] wrote {a.out} (best val mse {card['val_loss']:.5f}, {res.stopped})")
        return 0
    if a.cmd == "hpo":
        import optuna

        torch.set_num_threads(a.threads)
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        log = _logger(a.log)
        if a.esr and not 0 < a.esr[0] < a.esr[1]:
            p.error(f"--esr {a.esr[0]:g} {a.esr[1]:g}: need 0 < LO < HI")
        if a.snr and not a.snr[0] < a.snr[1]:
            p.error(f"--snr {a.snr[0]:g} {a.snr[1]:g}: need LO < HI")
        given = {"esr": tuple(a.esr) if a.esr else None, "esr_jitter": a.esr_jitter,
                 "snr_db": tuple(a.snr) if a.snr else None}
        windows = replace(gdata.SceneRanges(), **{k: v for k, v in given.items() if v is not None})
        st = run_search(a.trials, a.storage or None, a.study, a.max_epochs, a.epoch_windows, timeout_s=a.timeout_s,
                        log=log, max_macs=a.max_macs, ranges=windows, chain=a.chain, recurrent=a.recurrent)
        done = [x for x in st.trials if x.state.name == "COMPLETE"]
        log(f"[hpo] {len(st.trials)} trials ({len(done)} complete, "
            f"{sum(x.state.name == 'PRUNED' for x in st.trials)} pruned)")
        if done:
            b = st.best_trial
            log(f"[hpo] best val mse {b.value:.5f} (trial {b.number}): {b.params} {b.user_attrs}")
            c = cheapest_near_best(st)
            log(f"[hpo] cheapest within 2 % of it: trial {c.number}, val mse {c.value:.5f}: {c.params} {c.user_attrs}")
        return 0
    if a.cmd == "relayout":
        for m in a.models:
            print(f"{m}: re-exported, {GRAPH_LAYOUT.split(' (')[0]}; largest output change {relayout(m):.2g}")
        return 0
    if a.cmd == "retag":
        retag(a.src, a.dst, a.name, a.topology, a.reproduce, a.note)
        print(f"wrote {a.dst} ({a.topology}, {a.name})")
        return 0
    if a.cmd == "annotate":
        annotate(a.model, a.key, a.text)
        print(f"{a.model}: card key {a.key!r} set")
        return 0
    if a.cmd == "quantize":
        card = quantize(a.src, a.dst)
        print(f"wrote {a.dst}: chip check {card['chip_check']['accuracy']} (float "
              f"{card['quantization']['float_chip_check']['accuracy']})")
        return 0
    res = load_checkpoint(a.checkpoint)
    card = export(res, a.out, a.reproduce or f"python -m trainer.general export {a.checkpoint} {a.out}",
                  json.loads(a.validated) if a.validated else None,
                  _card_extra(a))
    print(f"wrote {a.out} (best val mse {card['val_loss']:.5f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
