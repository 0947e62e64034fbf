"""Training: loss goes down, checkpoints resume exactly, the CLI and the HPO run at a tiny budget."""

import json

import numpy as np
import pytest
import torch

from receiver.equalizers.windows import zscore
from trainer import data, export, nets, train
from trainer.config import TrainConfig

TINY = dict(pairs=200, batch_size=16, threads=1, progress=False, seed=3, patience=10, snr_db=(20.0, 40.0))


@pytest.fixture(scope="module")
def tiny_split():
    cfg = data.make_config(444.0, snr_db=(20.0, 40.0))
    return data.make_split(cfg, 200, 0.1, seed=3)


def test_zscore_is_per_window_and_idempotent():
    rng = np.random.default_rng(0)
    x = (rng.normal(5, 3, size=(4, 1, 256, 16)) * np.arange(1, 5)[:, None, None, None]).astype(np.float32)
    z = zscore(x)
    assert np.allclose(z.mean(axis=(1, 2, 3)), 0, atol=1e-5)
    assert np.allclose(z.std(axis=(1, 2, 3)), 1, atol=1e-4)
    assert np.allclose(zscore(z), z, atol=1e-5)
    assert np.all(zscore(np.ones((1, 1, 256, 16))) == 0)  # a flat window: zeros, not NaN


def test_split_is_reproducible_and_sized(tiny_split):
    again = data.make_split(data.make_config(444.0, snr_db=(20.0, 40.0)), 200, 0.1, seed=3)
    assert tiny_split.x_train.shape == (180, 1, 256, 16) and tiny_split.x_val.shape == (20, 1, 256, 16)
    assert np.array_equal(tiny_split.x_val, again.x_val)


def test_chip_truth_matches_the_generators_targets():
    cfg = data.make_config(312.0, snr_db=(30.0, 30.0))
    x, y, truth = data.generate_with_truth(cfg, 20, seed=9)
    dec, tru = data.chip_decisions(y, truth)
    assert dec.size > 20 * 40  # ~50 chips per 256-row window at 5 rows per chip
    assert np.array_equal(dec, tru)
    dec, tru = data.chip_decisions(1 - y, truth)
    assert not np.any(dec == tru)


def test_short_training_lowers_validation_loss(tiny_split):
    torch.manual_seed(3)
    before = train.evaluate(nets.build("cae2"), tiny_split.x_val, tiny_split.y_val, torch.device("cpu"))
    res = train.train(TrainConfig(epochs=3, **TINY), split=tiny_split)
    assert [h["epoch"] for h in res.history] == [0, 1, 2]
    assert res.best_val < 0.75 * before, (before, res.history)
    assert res.history[-1]["val_loss"] < res.history[0]["val_loss"]


def test_checkpoint_resumes_to_the_same_weights(tmp_path, tiny_split):
    ck = tmp_path / "run.pt"
    full = train.train(TrainConfig(epochs=3, **TINY), split=tiny_split)
    part = train.train(TrainConfig(epochs=2, **TINY), checkpoint=ck, split=tiny_split)
    assert len(part.history) == 2
    resumed = train.train(TrainConfig(epochs=3, **TINY), checkpoint=ck, resume=True, split=tiny_split)
    assert [h["epoch"] for h in resumed.history] == [0, 1, 2]
    assert resumed.best_val == pytest.approx(full.best_val, rel=1e-5)
    for a, b in zip(full.model.state_dict().values(), resumed.model.state_dict().values()):
        assert torch.allclose(a, b, atol=1e-6)
    # resuming a run that already reached its epochs trains no further
    again = train.train(TrainConfig(epochs=3, **TINY), checkpoint=ck, resume=True, split=tiny_split)
    assert len(again.history) == 3 and again.best_val == resumed.best_val


def test_resume_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        train.train(TrainConfig(epochs=1, **TINY), checkpoint=tmp_path / "none.pt", resume=True)


def test_early_stopping_stops_and_keeps_best(tiny_split):
    cfg = TrainConfig(epochs=30, **{**TINY, "patience": 1, "lr": 0.05, "pairs": 200})
    res = train.train(cfg, split=tiny_split)
    vals = [h["val_loss"] for h in res.history]
    assert res.best_val == min(vals)
    if len(vals) < 30:
        assert "early stop" in res.stopped


def test_weight_penalty_counts_weights_not_biases():
    m = nets.build("cae2")
    for p in m.parameters():
        torch.nn.init.constant_(p, 0.5)
    n_w = sum(p.numel() for p in m.parameters() if p.ndim > 1)
    assert float(train.weight_penalty(m, 1.0, 0.0).detach()) == pytest.approx(0.5 * n_w)
    assert float(train.weight_penalty(m, 0.0, 1.0).detach()) == pytest.approx(0.25 * n_w)


def test_mlp_trains_on_tall_windows_and_answers_for_256_rows():
    sp = nets.mlp.tall_split(data.make_config(444.0, snr_db=(20.0, 40.0)), 60, 0.1, seed=1)
    assert sp.x_train.shape[2] == 256 + 499 and sp.y_train.shape[2] == 256
    res = train.train(TrainConfig(topology="mlp", epochs=2, **{**TINY, "lr": 3e-4}), split=sp)
    xb = torch.from_numpy(sp.x_val[:3])
    assert nets.family_of(res.model).predict(res.model, xb).shape == (3, 1, 256, 16)
    assert res.history[-1]["val_loss"] < res.history[0]["val_loss"]


def test_cli_help_and_tiny_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        train.main(["--help"])
    assert e.value.code == 0
    assert "--snr-db" in capsys.readouterr().out
    out = tmp_path / "m.onnx"
    rc = train.main(["--pairs", "40", "--epochs", "1", "--threads", "1", "--quiet", "--exposure-us", "312",
                     "--out", str(out)])
    assert rc == 0 and out.exists() and (tmp_path / "m.pt").exists()
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["scene"]["exposure_us"] == 312.0 and card["params"] == 79_185
    assert card["training"]["epochs_run"] == 1 and "occ-train" in card["reproduce"]


def test_cli_refuses_bad_link(capsys):
    assert train.main(["--exposure-us", "-5", "--quiet"]) == 2
    assert "exposure_us" in capsys.readouterr().err


def test_hpo_runs_at_a_tiny_budget(tmp_path):
    optuna = pytest.importorskip("optuna")
    from trainer import hpo

    optuna.logging.set_verbosity(optuna.logging.ERROR)
    storage = f"sqlite:///{tmp_path}/hpo.db"
    study = hpo.run_search(444.0, trials=3, pairs=24, max_epochs=2, storage=storage, study_name="t", threads=1)
    assert len(study.trials) == 3
    assert isinstance(study.pruner, optuna.pruners.HyperbandPruner)
    complete = [t for t in study.trials if t.state.name == "COMPLETE"]
    for t in complete:
        assert 0 < t.value < 1 and t.params["stages"] in (2, 3) and t.params["lr"] in (0.01, 0.001)
    # the study persisted in SQLite and continues
    again = hpo.run_search(444.0, trials=1, pairs=24, max_epochs=2, storage=storage, study_name="t", threads=1)
    assert len(again.trials) == 4


def test_fine_tune_from_an_exported_onnx_starts_from_its_weights(tmp_path, tiny_split):
    res = train.train(TrainConfig(epochs=1, **TINY), split=tiny_split)
    path = tmp_path / "parent.onnx"
    export.export_trained(res, path, version="t")
    back = export.load_onnx_weights(path)
    for a, b in zip(res.model.state_dict().values(), back.state_dict().values()):
        assert torch.equal(a, b)
    child = train.train(TrainConfig(epochs=1, init_from=str(path), **TINY), split=tiny_split)
    assert child.history[0]["epoch"] == -1
    assert child.history[0]["val_loss"] == pytest.approx(res.best_val, rel=1e-5)
