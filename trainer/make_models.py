"""Reproduce every shipped model in ``models/`` with one command (``make models``).

The plan is fixed and written into each card: the two-stage CAE at 444 us is
trained from scratch, its neighbours are fine-tuned outward from it
(444 -> 312 -> 161, 444 -> 520 -> 633); the same for the three-stage CAE; then
the MLP baseline at 444 us.  Each model is checked after export: run through
onnxruntime on fresh synthetic windows of its own exposure at high SNR, hard
chip decisions must be right for at least 99.9 % of >= 20,000 chips; the
measured figure goes into the card.  (The column-combining cae1d family and
the int8 models are not planned here: ``make models`` re-makes them from the
occ-train and quantize commands their cards record, with ``trainer.reproduce``.)

    python -m trainer.make_models                 # everything missing, in priority order
    python -m trainer.make_models --only cae2_444us --force
    python -m trainer.make_models --list

The budget is small on purpose (a 2-core shared CPU): see ``PLAN`` and
docs/training.md.  Checkpoints live in build/train/ so an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from . import data

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
WORK = REPO / "build" / "train"
EXPOSURES_US = (161.0, 312.0, 444.0, 520.0, 633.0)
CHECK_SNR_DB = 30.0  # camera domain, "high SNR" for the shipped-model check
CHECK_CHIPS = 20_000
CHECK_BAR = 0.999


@dataclass(frozen=True)
class Job:
    topology: str
    exposure_us: float
    pairs: int
    epochs: int
    patience: int
    max_minutes: float
    init_from: str | None = None  # name of the job whose checkpoint seeds this one
    seed: int = 0

    @property
    def name(self) -> str:
        return f"{self.topology}_{self.exposure_us:g}us"


def _plan() -> list[Job]:
    jobs = []
    # (topology, pairs, max epochs, max minutes) from scratch at 444 us, then fine-tunes of 8,000 pairs x 3 epochs
    for topo, scratch_pairs, scratch_epochs, scratch_min, ft_min in (("cae2", 24_000, 14, 24.0, 5.0),
                                                                    ("cae3", 16_000, 6, 14.0, 5.0)):
        jobs.append(Job(topo, 444.0, scratch_pairs, scratch_epochs, 3, scratch_min, None, seed=0))
        for exp, parent in ((312.0, 444.0), (520.0, 444.0), (161.0, 312.0), (633.0, 520.0)):
            jobs.append(Job(topo, exp, 8_000, 3, 2, ft_min, f"{topo}_{parent:g}us", seed=int(exp)))
    jobs.append(Job("mlp", 444.0, 8_000, 4, 2, 6.0, None, seed=0))
    return jobs


PLAN = _plan()


def command_for(job: Job, threads: int) -> list[str]:
    args = ["--topology", job.topology, "--exposure-us", f"{job.exposure_us:g}", "--pairs", str(job.pairs),
            "--epochs", str(job.epochs), "--patience", str(job.patience), "--max-minutes", f"{job.max_minutes:g}",
            "--seed", str(job.seed), "--threads", str(threads),
            "--checkpoint", str((WORK / f"{job.name}.pt").relative_to(REPO)), "--no-export"]
    if job.init_from:
        parent = WORK / f"{job.init_from}.pt"
        if not parent.exists() and (MODELS / f"{job.init_from}.onnx").exists():
            parent = MODELS / f"{job.init_from}.onnx"
        args += ["--init-from", str(parent.relative_to(REPO))]
    return args


def measure_chip_accuracy(model_path: str | Path, n_chips: int = CHECK_CHIPS, snr_db: float = CHECK_SNR_DB,
                          seed: int = 12345, threads: int = 1) -> dict:
    """Hard-chip accuracy of an ONNX model on fresh synthetic windows of its own exposure.

    Windows come from the paper's generator (camera-domain SNR ``snr_db``), are
    z-scored and run through onnxruntime; each chip wholly inside a window is
    decided from the mean output over its central rows (``data.chip_decisions``).
    For the MLP the window's column mean is run as one column.
    """
    from receiver.equalizers.models import load_onnx

    m = load_onnx(model_path, threads=threads)
    info = m.info
    cfg = data.make_config(info.exposure_us, info.row_period_us, info.symbol_us, (snr_db, snr_db), "camera")
    taps = 500
    if info.topology == "mlp":  # tall windows: the MLP answers for the central 256 rows with full context
        cfg = replace(cfg, rows=cfg.rows + taps - 1)
    right = total = windows = 0
    sq = 0.0
    k = 0
    while total < n_chips:
        x, y, truth = data.generate_with_truth(cfg, 200, seed=seed + k)
        z = data.zscore(x)
        if info.topology == "mlp":
            out = m.run(z.mean(axis=3))[..., None]
            lo = (taps - 1) // 2
            truth.inside &= (truth.first_row >= lo) & (truth.first_row + truth.rows_per_chip <= lo + 256)
        else:
            out = np.concatenate([m.run(z[i : i + 100]) for i in range(0, len(z), 100)])
        if info.topology == "mlp":
            lo = (taps - 1) // 2
            sq += float(((out[:, :, lo : lo + 256] - y[:, :, lo : lo + 256, :1]) ** 2).mean()) * len(x)
        else:
            sq += float(((out - y) ** 2).mean()) * len(x)
        windows += len(x)
        dec, tru = data.chip_decisions(out, truth)
        right += int((dec == tru).sum())
        total += int(dec.size)
        k += 1
    return {"chips": total, "errors": total - right, "accuracy": right / total, "mse": sq / windows,
            "windows": windows, "snr_db": snr_db,
            "snr_domain": "camera", "seed": seed}


def run_job(job: Job, threads: int, force: bool) -> dict:
    from . import train

    WORK.mkdir(parents=True, exist_ok=True)
    out = MODELS / f"{job.name}.onnx"
    ckpt = WORK / f"{job.name}.pt"
    argv = command_for(job, threads)
    cfg = train.config_from_args(train.build_parser().parse_args(argv))
    resume = ckpt.exists() and not force
    t0 = time.time()
    print(f"[make_models] {job.name}: occ-train {' '.join(argv)}{' (resuming)' if resume else ''}", flush=True)
    res = train.train(cfg, checkpoint=ckpt, resume=resume)
    acc = measure_chip_accuracy_after_export(job, res, out, argv, threads)
    print(f"[make_models] {job.name}: val mse {res.best_val:.5f}, chip accuracy {acc['accuracy']:.5f} "
          f"({acc['errors']} errors / {acc['chips']} chips at {acc['snr_db']:g} dB), "
          f"{(time.time() - t0) / 60:.1f} min", flush=True)
    return acc


def measure_chip_accuracy_after_export(job: Job, res, out: Path, argv: list[str], threads: int) -> dict:
    """Export a job's result with its card (the plan and the commands in it) and the chip check; returns the check."""
    from . import train

    reproduce = {"all_models": "make models  (python -m trainer.make_models)",
                 "this_model": f"python -m trainer.make_models --only {job.name} --force",
                 "occ_train": "occ-train " + " ".join(argv)}
    plan = {"job": job.__dict__, "fine_tuned_from": job.init_from}
    card = train.export_checked(res, out, reproduce=reproduce["this_model"],
                                extra={"reproduce_detail": reproduce, "plan": plan}, threads=threads)
    return card["chip_check"]


def export_from_checkpoint(job: Job, threads: int) -> dict:
    """Export (and check) the best weights of a job's checkpoint as it stands, e.g. of a run in progress."""
    from . import export

    res = export.result_from_checkpoint(WORK / f"{job.name}.pt")
    res.stopped = f"exported from the checkpoint after {len(res.history)} epoch(s) (run in progress or interrupted)"
    return measure_chip_accuracy_after_export(job, res, MODELS / f"{job.name}.onnx", command_for(job, threads),
                                              threads)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.make_models", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="*", default=None, metavar="NAME", help="jobs to run, e.g. cae2_444us")
    p.add_argument("--force", action="store_true", help="retrain even if the model exists (ignores checkpoints)")
    p.add_argument("--threads", type=int, default=2, help="torch threads for training")
    p.add_argument("--list", action="store_true", help="print the plan and exit")
    p.add_argument("--export-only", action="store_true",
                   help="export and check the best weights of existing checkpoints without training")
    p.add_argument("--summary", action="store_true", help="print a markdown table of the shipped models' cards")
    p.add_argument("--snr-table", action="store_true",
                   help="print chip errors / chips of each shipped model at 0..30 dB (camera domain), markdown")
    p.add_argument("--chips", type=int, default=CHECK_CHIPS, help="chips per cell of --snr-table")
    p.add_argument("--check", action="store_true", help="only measure the chip accuracy of the shipped models")
    a = p.parse_args(argv)
    import os

    import torch

    torch.set_num_threads(a.threads)
    os.chdir(REPO)  # checkpoint paths in the plan are relative to the repository
    jobs = [j for j in PLAN if a.only is None or j.name in a.only]
    if a.only:
        unknown = set(a.only) - {j.name for j in PLAN}
        if unknown:
            p.error(f"unknown job(s) {sorted(unknown)}; known: {[j.name for j in PLAN]}")
    if a.list:
        for j in PLAN:
            print(f"{j.name:14s} occ-train {' '.join(command_for(j, a.threads))}")
        return 0
    if a.export_only:
        for j in jobs:
            if (WORK / f"{j.name}.pt").exists():
                acc = export_from_checkpoint(j, a.threads)
                print(f"{j.name}: exported; chip accuracy {acc['accuracy']:.5f} ({acc['errors']}/{acc['chips']})")
        return 0
    if a.summary:
        print("| model | init | pairs | epochs | train MSE | val MSE (0-40 dB mix) | MSE at 30 dB | "
              "chip errors at 30 dB | minutes |")
        print("|---|---|---|---|---|---|---|---|---|")
        for j in jobs:
            path = MODELS / f"{j.name}.json"
            if not path.exists():
                print(f"| {j.name} | not trained yet | | | | | | | |")
                continue
            c = json.loads(path.read_text())
            t, ch = c["training"], c.get("chip_check", {})
            print(f"| {j.name} | {t['init_from'] and Path(t['init_from']).stem or 'scratch'} | {c['data']['pairs']} | "
                  f"{t['epochs_run']} | {c['train_loss']:.4f} | {c['val_loss']:.4f} | {ch.get('mse', float('nan')):.4f} | "
                  f"{ch.get('errors')}/{ch.get('chips')} | {t['seconds'] / 60:.1f} |")
        return 0
    if a.snr_table:
        snrs = (0.0, 5.0, 10.0, 15.0, 20.0, 30.0)
        print("| model | val MSE | " + " | ".join(f"{x:g} dB" for x in snrs) + " |")
        print("|---|---|" + "---|" * len(snrs))
        for j in jobs:
            path = MODELS / f"{j.name}.onnx"
            if not path.exists():
                continue
            card = json.loads(path.with_suffix(".json").read_text())
            cells = []
            for snr in snrs:
                acc = measure_chip_accuracy(path, n_chips=a.chips, snr_db=snr, seed=4242)
                cells.append(f"{acc['errors']}/{acc['chips']}")
            print(f"| {j.name} | {card['val_loss']:.4f} | " + " | ".join(cells) + " |", flush=True)
        return 0
    if a.check:
        bad = 0
        for j in jobs:
            path = MODELS / f"{j.name}.onnx"
            if not path.exists():
                print(f"{j.name}: missing")
                continue
            acc = measure_chip_accuracy(path)
            bad += acc["accuracy"] < CHECK_BAR
            print(f"{j.name}: {acc['accuracy']:.5f} ({acc['errors']}/{acc['chips']} chip errors)")
        return 1 if bad else 0
    failed = []
    for j in jobs:
        out = MODELS / f"{j.name}.onnx"
        if out.exists() and not a.force and a.only is None:
            print(f"[make_models] {j.name}: {out.name} exists, skipped (use --force to retrain)")
            continue
        if j.init_from and not (WORK / f"{j.init_from}.pt").exists():
            if (MODELS / f"{j.init_from}.onnx").exists():
                # same weights as the parent's checkpoint (its best), e.g. on a fresh clone with --only
                print(f"[make_models] {j.name}: no checkpoint of {j.init_from}; fine-tuning from "
                      f"models/{j.init_from}.onnx", flush=True)
            else:
                print(f"[make_models] {j.name}: needs {j.init_from} first; skipped", flush=True)
                failed.append(j.name)
                continue
        acc = run_job(j, a.threads, a.force)
        if not acc["passed"]:
            failed.append(j.name)
    if failed:
        print(f"[make_models] below the bar or skipped: {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
