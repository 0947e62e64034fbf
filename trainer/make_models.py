"""Reproduce every shipped model in ``models/`` with one command (``make models``).

The plan is fixed and written into each card: the two-stage CAE at 444 us is
trained from scratch, its neighbours are fine-tuned outward from it
(444 -> 312 -> 161, 444 -> 520 -> 633); the same for the three-stage CAE; then
the MLP baseline at 444 us.  Each model is checked after export (``trainer.check``: run
through onnxruntime on fresh synthetic windows of its own exposure at high SNR,
hard chip decisions must be right for at least 99.9 % of >= 20,000 chips); the
measured figure goes into the card.  (The column-combining cae1d family and
the int8 models are not planned here: ``make models`` re-makes them from the
occ-train and quantize commands their cards record, with ``trainer.reproduce``.)

    python -m trainer.make_models                 # everything missing, in priority order
    python -m trainer.make_models --only cae2_444us --force
    python -m trainer.make_models --list          # also --summary, --snr-table, --check, --export-only

The budget is small on purpose (a 2-core shared CPU): see ``PLAN`` and
docs/training.md.  Checkpoints live in build/train/ so an interrupted run
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from . import checkpoint, export, train
from .check import CHECK_BAR, CHECK_CHIPS, measure_chip_accuracy
from .config import TrainResult

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "models"
WORK = REPO / "build" / "train"
EXPOSURES_US = (161.0, 312.0, 444.0, 520.0, 633.0)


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


def run_job(job: Job, threads: int, force: bool) -> dict:
    WORK.mkdir(parents=True, exist_ok=True)
    out = MODELS / f"{job.name}.onnx"
    ckpt = WORK / f"{job.name}.pt"
    argv = command_for(job, threads)
    cfg = train.config_from_args(train.build_parser().parse_args(argv))
    resume = ckpt.exists() and not force
    t0 = time.time()
    print(f"[make_models] {job.name}: occ-train {' '.join(argv)}{' (resuming)' if resume else ''}", flush=True)
    res = train.train(cfg, checkpoint=ckpt, resume=resume)
    acc = export_job(job, res, out, argv, threads)
    print(f"[make_models] {job.name}: val mse {res.best_val:.5f}, chip accuracy {acc['accuracy']:.5f} "
          f"({acc['errors']} errors / {acc['chips']} chips at {acc['snr_db']:g} dB), "
          f"{(time.time() - t0) / 60:.1f} min", flush=True)
    return acc


def export_job(job: Job, res: TrainResult, out: Path, argv: list[str], threads: int) -> dict:
    """Export a job's result with its card (the plan and the commands in it) and the chip check; returns the check."""
    reproduce = {"all_models": "make models  (python -m trainer.make_models)",
                 "this_model": f"python -m trainer.make_models --only {job.name} --force",
                 "occ_train": "occ-train " + " ".join(argv)}
    plan = {"job": job.__dict__, "fine_tuned_from": job.init_from}
    card = export.export_trained(res, out, reproduce=reproduce["this_model"], check_chips=True, threads=threads,
                                 extra={"reproduce_detail": reproduce, "plan": plan})
    return card["chip_check"]


def export_from_checkpoint(job: Job, threads: int) -> dict:
    """Export (and check) the best weights of a job's checkpoint as it stands, e.g. of a run in progress."""
    res = checkpoint.result_of(WORK / f"{job.name}.pt")
    res.stopped = f"exported from the checkpoint after {len(res.history)} epoch(s) (run in progress or interrupted)"
    return export_job(job, res, MODELS / f"{job.name}.onnx", command_for(job, threads), threads)


# The subcommands (``main`` picks one by its flag); each returns the exit status.

def list_plan(jobs: list[Job], a: argparse.Namespace) -> int:
    for j in PLAN:
        print(f"{j.name:14s} occ-train {' '.join(command_for(j, a.threads))}")
    return 0


def export_only(jobs: list[Job], a: argparse.Namespace) -> int:
    for j in jobs:
        if (WORK / f"{j.name}.pt").exists():
            acc = export_from_checkpoint(j, a.threads)
            print(f"{j.name}: exported; chip accuracy {acc['accuracy']:.5f} ({acc['errors']}/{acc['chips']})")
    return 0


def summary(jobs: list[Job], a: argparse.Namespace) -> int:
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


def snr_table(jobs: list[Job], a: argparse.Namespace) -> int:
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


def check_shipped(jobs: list[Job], a: argparse.Namespace) -> int:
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


def train_jobs(jobs: list[Job], a: argparse.Namespace) -> int:
    """The default: train, export and check every job that is missing (or every ``--only`` job)."""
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


SUBCOMMANDS = {"list": list_plan, "export_only": export_only, "summary": summary, "snr_table": snr_table,
               "check": check_shipped}


def build_parser() -> argparse.ArgumentParser:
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
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    os.chdir(REPO)  # checkpoint paths in the plan are relative to the repository
    jobs = [j for j in PLAN if a.only is None or j.name in a.only]
    if a.only:
        unknown = set(a.only) - {j.name for j in PLAN}
        if unknown:
            p.error(f"unknown job(s) {sorted(unknown)}; known: {[j.name for j in PLAN]}")
    command = next((f for flag, f in SUBCOMMANDS.items() if getattr(a, flag)), train_jobs)
    return command(jobs, a)


if __name__ == "__main__":
    sys.exit(main())
