"""Hyperparameter search over the paper's Table 1 space with Optuna's Hyperband pruner.

Space: 2 or 3 encoder stages; per stage filters 8..64 in steps of 8, kernel
rows and columns 2..5, pooling rows and columns 1, 2 or 4; the output kernel
2..5 x 2..5; Adam learning rate 0.01 or 0.001.  A layout whose poolings do not
divide the 256 x 16 window is pruned at once.  The resource Hyperband shares
out is the training epoch; the objective is the validation MSE.

The study lives in SQLite by default (``build/hpo/occ-hpo.db``) so a search
can be resumed, inspected with ``optuna-dashboard``, or shared by several
workers started with the same ``--storage`` and ``--study``.

    python -m trainer.hpo --exposure-us 444 --trials 40 --max-epochs 9
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import optuna

from . import data, nets, train
from .config import DEFAULT_SNR_DB, TrainConfig

FILTERS = list(range(8, 65, 8))
KERNEL_SIDES = [2, 3, 4, 5]
POOL_SIDES = [1, 2, 4]
LEARNING_RATES = [0.01, 0.001]
DEFAULT_STORAGE = "sqlite:///build/hpo/occ-hpo.db"


def suggest_arch(trial) -> tuple[nets.cae.CAEConfig, float]:
    n = trial.suggest_categorical("stages", [2, 3])
    stages = []
    for i in range(n):
        stages.append(nets.cae.Stage(
            trial.suggest_int(f"filters_{i}", 8, 64, step=8),
            (trial.suggest_categorical(f"kernel_rows_{i}", KERNEL_SIDES),
             trial.suggest_categorical(f"kernel_cols_{i}", KERNEL_SIDES)),
            (trial.suggest_categorical(f"pool_rows_{i}", POOL_SIDES),
             trial.suggest_categorical(f"pool_cols_{i}", POOL_SIDES)),
        ))
    out_k = (trial.suggest_categorical("out_kernel_rows", KERNEL_SIDES),
             trial.suggest_categorical("out_kernel_cols", KERNEL_SIDES))
    lr = trial.suggest_categorical("lr", LEARNING_RATES)
    return nets.cae.CAEConfig(tuple(stages), out_k, name=f"cae{n}"), lr


def run_search(exposure_us: float = 444.0, trials: int = 20, pairs: int = 4000, max_epochs: int = 9,
               min_epochs: int = 1, storage: str | None = DEFAULT_STORAGE, study_name: str = "occ-cae",
               seed: int = 0, snr_db=DEFAULT_SNR_DB, threads: int = 0, timeout_s: float | None = None,
               progress: bool = False):
    """Run (or continue) a study; returns the Optuna study."""
    if storage and storage.startswith("sqlite:///"):
        Path(storage[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    gcfg = data.make_config(exposure_us, snr_db=snr_db)
    split = data.make_split(gcfg, pairs, 0.1, seed)

    def objective(trial):
        arch, lr = suggest_arch(trial)
        if not nets.cae.valid_for_window(arch):
            raise optuna.TrialPruned(f"poolings {nets.cae.pooling_factor(arch)} do not divide the window {nets.WINDOW}")
        trial.set_user_attr("params", nets.count_params(nets.from_config(arch)))
        cfg = TrainConfig(topology=arch.name, exposure_us=exposure_us, pairs=pairs, epochs=max_epochs,
                                lr=lr, patience=max_epochs, seed=seed, threads=threads, progress=progress,
                                snr_db=tuple(snr_db))

        def report(epoch, val):
            trial.report(val, epoch + 1)
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at epoch {epoch + 1} (val mse {val:.5f})")

        res = train.train(cfg, split=split, arch=arch, on_epoch=report)
        return res.best_val

    pruner = optuna.pruners.HyperbandPruner(min_resource=min_epochs, max_resource=max_epochs, reduction_factor=3)
    sampler = optuna.samplers.TPESampler(seed=seed)
    study = optuna.create_study(study_name=study_name, storage=storage, direction="minimize",
                                pruner=pruner, sampler=sampler, load_if_exists=True)
    study.optimize(objective, n_trials=trials, timeout=timeout_s, show_progress_bar=progress)
    return study


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.hpo", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--exposure-us", type=float, default=444.0)
    p.add_argument("--trials", type=int, default=20, help="trials this worker runs")
    p.add_argument("--pairs", type=int, default=4000, help="synthetic pairs shared by all trials (90/10 split)")
    p.add_argument("--max-epochs", type=int, default=9, help="Hyperband's largest budget, in epochs")
    p.add_argument("--min-epochs", type=int, default=1, help="Hyperband's smallest budget, in epochs")
    p.add_argument("--storage", default=DEFAULT_STORAGE, help="Optuna storage URL ('' for in-memory)")
    p.add_argument("--study", default="occ-cae", help="study name (workers sharing a storage share it)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--snr-db", type=float, nargs=2, default=list(DEFAULT_SNR_DB), metavar=("LO", "HI"))
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--timeout-s", type=float, default=None, help="stop starting trials after this long")
    a = p.parse_args(argv)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = run_search(a.exposure_us, a.trials, a.pairs, a.max_epochs, a.min_epochs, a.storage or None, a.study,
                       a.seed, tuple(a.snr_db), a.threads, a.timeout_s, progress=True)
    done = [t for t in study.trials if t.state.name == "COMPLETE"]
    print(f"{len(study.trials)} trials ({len(done)} complete, "
          f"{sum(t.state.name == 'PRUNED' for t in study.trials)} pruned)")
    if done:
        b = study.best_trial
        print(f"best val mse {b.value:.5f} (trial {b.number}, {b.user_attrs.get('params')} parameters): {b.params}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
