"""The scene-general CAE's torch side: network, generator, training with resume, export, search."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from receiver.equalizers import models
from receiver.frontend import resample
from receiver.phy.link import LinkParams
from trainer import general, general_data as gdata
from trainer.nets import general as gnets


def test_network_shapes_and_cost():
    cfg = gnets.GeneralConfig()
    net = gnets.GeneralCAE(cfg).eval()
    x = torch.randn(3, 2, 256, 16)
    with torch.no_grad():
        y = net(x)
    assert y.shape == (3, 1, 256, 1)
    assert float(y.min()) >= 0 and float(y.max()) <= 1
    # cheap enough for the default path: about the cae1d-lite's 2.6 M MACs per window, far below cae2's 46.8 M
    assert gnets.macs_per_window(cfg) < 4_000_000
    with pytest.raises(ValueError, match="poolings"):
        gnets.GeneralConfig(filters=(8,) * 9, kernels=(3,) * 9)


def test_film_starts_neutral_and_then_reads_the_esr_plane():
    torch.manual_seed(0)
    net = gnets.GeneralCAE().eval()
    x = torch.randn(2, 2, 256, 16)
    a, b = x.clone(), x.clone()
    a[:, 1], b[:, 1] = 0.0, 1.0
    with torch.no_grad():
        assert torch.allclose(net(a), net(b))  # zero-initialised FiLM: no effect before training
        torch.nn.init.normal_(net.film[2].weight, std=0.5)
        assert (net(a) - net(b)).abs().mean() > 1e-3
    blind = gnets.GeneralCAE(gnets.GeneralConfig(conditioned=False)).eval()
    with torch.no_grad():
        assert torch.equal(blind(a), blind(b))


def test_generator_windows_follow_the_physics():
    r = gdata.SceneRanges(edge_fraction=0.0)
    x, y, m, meta = gdata.generate(r, 600, seed=4, return_meta=True)
    assert x.shape == (600, 2, 256, 16) and y.shape == (600, 1, 256, 1) and m.shape == y.shape
    assert np.isfinite(x).all() and set(np.unique(y)) <= {0.0, 1.0}
    assert (m == 1).all()
    np.testing.assert_allclose(x[:, 0].mean(axis=(1, 2)), 0, atol=1e-4)  # z-scored
    np.testing.assert_allclose(x[:, 1, 0, 0], np.log10(meta["esr_declared"]), rtol=1e-5)
    ratio = meta["esr_declared"] / meta["esr"]
    assert (np.abs(ratio - 1) <= 0.2 + 1e-9).all() and (ratio != 1).mean() > 0.3
    assert meta["esr"].min() >= 0.3 and meta["esr"].max() <= 11.0
    assert meta["rows_per_chip"].min() >= 2.5 and meta["rows_per_chip"].max() <= 9.0
    # at short exposure and high SNR the resampled window is the chip sequence itself (the target, up to
    # the half-exposure delay)
    easy = (meta["esr"] < 0.5) & (meta["snr_db"] > 25)
    assert easy.sum() >= 10
    c = [np.corrcoef(x[i, 0].mean(axis=1), y[i, 0, :, 0])[0, 1] for i in np.nonzero(easy)[0]]
    assert np.mean(c) > 0.7
    # long exposures smear: the same correlation is much weaker
    hard = (meta["esr"] > 6) & (meta["snr_db"] > 25)
    c_hard = [np.corrcoef(x[i, 0].mean(axis=1), y[i, 0, :, 0])[0, 1] for i in np.nonzero(hard)[0]]
    assert np.mean(np.abs(c_hard)) < np.mean(c) - 0.3


def test_edge_windows_are_masked():
    x, y, m = gdata.generate(gdata.SceneRanges(edge_fraction=1.0), 50, seed=5)
    dark = (m[:, 0, :, 0] == 0).sum(axis=1)
    assert (dark >= 1).all() and (dark <= 60).all()


def test_generator_uses_the_receivers_resampling(monkeypatch):
    calls = []
    real = resample.taps

    def spy(*a, **k):
        calls.append(a[0])
        return real(*a, **k)

    monkeypatch.setattr(resample, "taps", spy)
    gdata.generate(gdata.SceneRanges(), 8, seed=0)
    assert calls, "the generator must resample with receiver.frontend.resample"


def _tiny_cfg(**kw) -> general.GeneralTrainConfig:
    kw.setdefault("arch", gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3,
                                              film_hidden=4).to_dict())
    return general.GeneralTrainConfig(epoch_windows=256, val_windows=128, batch_size=32, **kw)


def test_training_learns_checkpoints_resumes_and_exports(tmp_path):
    ckpt = tmp_path / "g.pt"
    res = general.train(_tiny_cfg(max_epochs=3), ckpt, log=lambda s: None)
    assert len(res.history) == 3 and res.history[-1]["val_loss"] < res.history[0]["val_loss"] + 0.05
    first_val = [h["val_loss"] for h in res.history]
    res2 = general.train(_tiny_cfg(max_epochs=5), ckpt, resume=True, log=lambda s: None)
    assert [h["epoch"] for h in res2.history] == [0, 1, 2, 3, 4]
    assert [h["val_loss"] for h in res2.history[:3]] == first_val  # resumed, not restarted
    out = tmp_path / "cae-general.onnx"
    card = general.export(res2, out, "python -m trainer.general train ...",
                          validated={"esr": [0.9, 8.5], "rows_per_chip": [3.2, 7.1]})
    saved = json.loads(out.with_suffix(".json").read_text())
    assert saved["general"]["validated"]["esr"] == [0.9, 8.5]
    assert len(saved["training"]["validation_curve"]) == 5 and saved["reproduce"]
    m = models.load_onnx(out)
    assert m.info.general["trained"]["esr"] == tuple(card["general"]["trained"]["esr"])
    x, _, _ = gdata.generate(gdata.SceneRanges(), 4, seed=9)
    with torch.no_grad():
        want = res2.model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(m.run(x), want, atol=1e-5)


def test_training_stops_when_the_validation_curve_is_flat(tmp_path):
    # lr halves after every epoch without improvement; with min_lr above lr / 2 the first plateau ends it
    res = general.train(_tiny_cfg(max_epochs=50, plateau=1, lr=1e-3, min_lr=6e-4), tmp_path / "c.pt",
                        log=lambda s: None)
    assert res.stopped.startswith("converged") and len(res.history) < 50


def test_annealing_halves_the_rate_every_epoch_at_the_end_of_the_budget(tmp_path):
    res = general.train(_tiny_cfg(max_epochs=3, max_minutes=10.0, anneal_minutes=10.0, plateau=100, min_lr=1e-5),
                        tmp_path / "a.pt", log=lambda s: None)
    assert [h["lr"] for h in res.history] == [2e-3, 1e-3, 5e-4]


def test_search_is_resumable_in_sqlite(tmp_path):
    optuna = pytest.importorskip("optuna")
    url = f"sqlite:///{tmp_path / 'hpo.db'}"
    general.run_search(2, url, "t", max_epochs=2, epoch_windows=64, val_windows=64, log=lambda s: None)
    st = general.run_search(1, url, "t", max_epochs=2, epoch_windows=64, val_windows=64, log=lambda s: None)
    assert len(st.trials) == 3
    assert all(t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED) for t in st.trials)


def test_the_chain_block_starts_as_the_identity_and_exports(tmp_path):
    # a warm start of the plain layout gains the chain block without changing its function; the block's
    # dilated convolutions survive the ONNX export and run in onnxruntime
    torch.manual_seed(3)
    plain_cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4)
    chain_cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4,
                                    chain_dilations=(20, 30), chain_width=4)
    assert gnets.GeneralConfig.from_dict(chain_cfg.to_dict()) == chain_cfg
    assert "chain_dilations" not in plain_cfg.to_dict()  # cards written before the block read as before
    assert gnets.macs_per_window(chain_cfg) == gnets.macs_per_window(plain_cfg) + 2 * 2 * 256 * 3 * 8 * 4
    plain = general.train(_tiny_cfg(max_epochs=1, arch=plain_cfg.to_dict()), tmp_path / "p.pt", log=lambda s: None)
    res = general.train(_tiny_cfg(max_epochs=0, arch=chain_cfg.to_dict(), init_from=str(tmp_path / "p.pt")),
                        None, log=lambda s: None)
    x, _, _ = gdata.generate(gdata.SceneRanges(), 4, seed=9)
    with torch.no_grad():
        a = plain.model(torch.from_numpy(x)).numpy()
        b = res.model(torch.from_numpy(x)).numpy()
    np.testing.assert_array_equal(a, b)
    with torch.no_grad():  # a trained block changes the output, and the exported graph agrees with torch
        for p in res.model.chain.parameters():
            torch.nn.init.normal_(p, std=0.2)
        want = res.model(torch.from_numpy(x)).numpy()
    assert np.abs(want - a).max() > 1e-3
    res.history = [{"epoch": 0, "train_loss": 0.1, "val_loss": 0.1, "val_row_error": 0.1, "lr": 1e-3, "seconds": 1}]
    res.best_val, res.seconds = 0.1, 1.0
    out = tmp_path / "chain.onnx"
    general.export(res, out, "python -m trainer.general train ...")
    np.testing.assert_allclose(models.load_onnx(out).run(x), want, atol=1e-5)
    with pytest.raises(SystemExit, match="another architecture"):
        other = gnets.GeneralConfig(filters=(8, 8, 16), kernels=(5, 5, 3), out_kernel=3, film_hidden=4).to_dict()
        general.train(_tiny_cfg(max_epochs=0, arch=other, init_from=str(tmp_path / "p.pt")), None, log=lambda s: None)


def test_the_recurrent_block_starts_as_the_identity_carries_far_and_exports(tmp_path):
    # a shipped model warm-starts a layout with the GRU at the bottleneck without changing its function; a
    # trained GRU lets a row's output depend on rows beyond the convolutions' reach; the side-by-side graph
    # onnxruntime runs is the same function
    torch.manual_seed(11)
    plain_cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4)
    rnn_cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4, recurrent=6)
    assert gnets.GeneralConfig.from_dict(rnn_cfg.to_dict()) == rnn_cfg
    assert "recurrent" not in plain_cfg.to_dict()  # cards written before the block read as before
    steps = 256 // 2 ** 3
    assert gnets.macs_per_window(rnn_cfg) == gnets.macs_per_window(plain_cfg) + steps * (2 * 3 * 6 * 14 + 2 * 6 * 8)
    plain = general.train(_tiny_cfg(max_epochs=1, arch=plain_cfg.to_dict()), None, log=lambda s: None)
    shipped = tmp_path / "plain.onnx"
    general.export(plain, shipped, "python -m trainer.general train ...")
    res = general.train(_tiny_cfg(max_epochs=0, arch=rnn_cfg.to_dict(), init_from=str(shipped)), None,
                        log=lambda s: None)
    x, _, _ = gdata.generate(gdata.SceneRanges(), 4, seed=9)
    with torch.no_grad():
        a = plain.model(torch.from_numpy(x)).numpy()
        b = res.model(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(a, b, atol=1e-6)
    net = res.model.eval()
    with torch.no_grad():
        for p in list(net.rnn.parameters()) + list(net.rnn_out.parameters()):
            torch.nn.init.normal_(p, std=0.5)
        want = net(torch.from_numpy(x)).numpy()
        far = x.copy()
        far[:, 0, 200:] += 3.0  # rows 200-255 only
        moved = np.abs(net(torch.from_numpy(far)).numpy() - want)[:, 0, :, 0]
        plain_moved = np.abs(plain.model(torch.from_numpy(far)).numpy() - a)[:, 0, :, 0]
    assert plain_moved[:, :100].max() == 0.0  # the convolutions alone do not reach 100 rows back
    assert moved[:, :100].max() > 1e-4  # the recurrence does
    for n in (1, 3):
        torch.testing.assert_close(net.run(torch.from_numpy(x[:n]), side_by_side=True),
                                   net(torch.from_numpy(x[:n])), atol=1e-6, rtol=0)
    res.history = [{"epoch": 0, "train_loss": 0.1, "val_loss": 0.1, "val_row_error": 0.1, "lr": 1e-3, "seconds": 1}]
    res.best_val, res.seconds = 0.1, 1.0
    out = tmp_path / "rnn.onnx"
    card = general.export(res, out, "python -m trainer.general train ...")
    assert card["architecture"]["recurrent"] == 6 and "bidirectional GRU of 6 units" in card["architecture"]["layout"]
    np.testing.assert_allclose(models.load_onnx(out).run(x), want, atol=1e-5)
    start = general.train(_tiny_cfg(max_epochs=0, arch=rnn_cfg.to_dict(), init_from=str(out)), None,
                          log=lambda s: None)  # and a model with the block warm-starts itself
    for k, v in net.state_dict().items():
        torch.testing.assert_close(start.model.state_dict()[k], v)


def test_resuming_a_run_that_spent_its_time_budget_trains_no_further(tmp_path):
    # a chain of commands (a card's reproduce) resumes its base checkpoint: the same budget must not add
    # an epoch each time; a larger budget continues
    ckpt = tmp_path / "t.pt"
    first = general.train(_tiny_cfg(max_epochs=50, max_minutes=1e-6), ckpt, log=lambda s: None)
    assert len(first.history) == 1 and first.stopped.startswith("time budget")
    again = general.train(_tiny_cfg(max_epochs=50, max_minutes=1e-6), ckpt, resume=True, log=lambda s: None)
    assert len(again.history) == 1
    more = general.train(_tiny_cfg(max_epochs=2, max_minutes=60.0), ckpt, resume=True, log=lambda s: None)
    assert len(more.history) == 2


def test_chain_search_runs_the_shipped_layout_first_and_picks_the_cheapest_near_the_best(tmp_path):
    optuna = pytest.importorskip("optuna")
    url = f"sqlite:///{tmp_path / 'chain.db'}"
    ranges = gdata.SceneRanges(esr=(2.8, 5.4), esr_jitter=0.03)
    st = general.run_search(2, url, "c", max_epochs=1, epoch_windows=32, val_windows=32, log=lambda s: None,
                            ranges=ranges, chain=True, max_macs=4_100_000)
    first = st.trials[0]
    assert first.params == general.SHIPPED_TRIAL
    shipped = gnets.GeneralConfig(chain_dilations=(20, 30, 40))  # -high's card: 16/32/32/32, 9/7/5/5, head 5
    assert first.user_attrs["macs_per_window"] == gnets.macs_per_window(shipped) == 4_041_744
    for t in st.trials:  # every layout the space makes is a valid network, its chain in whole bits
        arch, _ = general.suggest(optuna.trial.FixedTrial(t.params))
        assert all(d % 10 == 0 for d in arch.chain_dilations)
    # the cost-aware choice: among trials within 2 % of the best MSE, the one with the fewest MACs
    st2 = optuna.create_study(direction="minimize")
    for value, macs in ((0.100, 4_000_000), (0.101, 1_000_000), (0.110, 500_000)):
        st2.add_trial(optuna.trial.create_trial(params={}, distributions={}, value=value,
                                                user_attrs={"macs_per_window": macs}))
    assert general.cheapest_near_best(st2).user_attrs["macs_per_window"] == 1_000_000
    assert general.cheapest_near_best(st2, tolerance=0.0).value == 0.100
    assert general.cheapest_near_best(optuna.create_study()) is None


def test_recurrent_search_runs_the_shipped_recurrent_mid_first_and_its_layouts_build(tmp_path):
    # the recurrent study's space holds the GRU; its first trial is the shipped -mid's layout exactly (the card's
    # arch), so every other trial is compared with it on the same budget and windows
    optuna = pytest.importorskip("optuna")
    from pathlib import Path

    url = f"sqlite:///{tmp_path / 'rnn.db'}"
    ranges = gdata.SceneRanges(esr=(2.8, 5.4), esr_jitter=0.03, snr_db=(3.0, 25.0))
    st = general.run_search(3, url, "r", max_epochs=1, epoch_windows=32, val_windows=32, log=lambda s: None,
                            ranges=ranges, recurrent=True, max_macs=4_100_000)
    assert st.trials[0].params == general.RECURRENT_TRIAL
    models = Path(__file__).parents[2] / "models"
    shipped = gnets.GeneralConfig.from_dict(json.loads((models / "cae-general-mid.json").read_text())["architecture"])
    others = [gnets.GeneralConfig.from_dict(json.loads((models / f"cae-general-{band}.json").read_text())["architecture"])
              for band in ("low", "high")]
    first, _ = general.suggest(optuna.trial.FixedTrial(st.trials[0].params), recurrent=True)
    assert first == shipped and others == [shipped, shipped] and first.recurrent == 32
    assert st.trials[0].user_attrs["macs_per_window"] == gnets.macs_per_window(shipped)
    for t in st.trials:  # every layout of the space is a network that runs, with a GRU of a listed size or none
        arch, _ = general.suggest(optuna.trial.FixedTrial(t.params), recurrent=True)
        assert arch.recurrent in general.RECURRENT_UNITS
        y = gnets.GeneralCAE(arch)(torch.zeros(1, 2, 256, 16))
        assert tuple(y.shape) == (1, 1, 256, 1) and torch.isfinite(y).all()
    # the plain chain space has no recurrent parameter
    assert "recurrent" not in general.SHIPPED_TRIAL


def test_export_records_where_the_layout_came_from(tmp_path):
    # the card of a searched layout names its study and trial, and a card re-made by its reproduce command
    # (train ... --architecture-search) keeps that record
    ckpt = tmp_path / "s.pt"
    general.train(_tiny_cfg(max_epochs=1), ckpt, log=lambda s: None)
    record = {"study": "cae-general-chain", "storage": "sqlite:///x.db", "trial": 41}
    out = tmp_path / "s.onnx"
    assert general.main(["export", str(ckpt), str(out), "--architecture-search", json.dumps(record)]) == 0
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["architecture_search"] == record
    assert general.main(["export", str(ckpt), str(tmp_path / "t.onnx")]) == 0
    assert "architecture_search" not in json.loads((tmp_path / "t.json").read_text())


def test_column_blur_correlates_neighbouring_columns_and_keeps_the_effective_snr():
    # a demosaic-like [a, 1 - 2a, a] blur of the noise: neighbours correlate, each row's column sum (what
    # the receiver's effective SNR reads, receiver.frontend.snr) is kept exactly, and the default
    # (column_blur = 0) draws the very windows it drew before the option existed
    rng = np.random.default_rng(1)
    noise = rng.standard_normal((400, 64, 16)).astype(np.float32)
    out = gdata.blur_columns(noise, np.random.default_rng(2), share=1.0, max_a=0.25)
    np.testing.assert_allclose(out.sum(axis=2), noise.sum(axis=2), atol=1e-4)
    inner = out[:, :, 2:14]
    rho = np.mean(inner[:, :, 1:] * inner[:, :, :-1]) / np.mean(inner * inner)
    # E[rho] over a ~ U(0, 0.25) is about 0.31; independent noise gives 0
    assert 0.2 < rho < 0.4
    assert np.abs(np.mean(noise[:, :, 1:] * noise[:, :, :-1])) < 0.02
    half = gdata.blur_columns(noise, np.random.default_rng(2), share=0.5, max_a=0.25)
    changed = np.abs(half - noise).max(axis=(1, 2)) > 0
    assert 0.4 < changed.mean() < 0.6
    plain = gdata.generate(gdata.SceneRanges(edge_fraction=0.0), 8, seed=5)[0]
    again = gdata.generate(gdata.SceneRanges(edge_fraction=0.0, column_blur=0.0), 8, seed=5)[0]
    blurred = gdata.generate(gdata.SceneRanges(edge_fraction=0.0, column_blur=1.0), 8, seed=5)[0]
    np.testing.assert_array_equal(plain, again)
    assert np.abs(blurred[:, 0] - plain[:, 0]).max() > 0.05
    # the rows' column means (the signal the equalizer follows) keep their shape: only the z-score's scale
    # moves (the window's spread drops with the per-pixel noise); the noise's texture is what changes
    for a, b in zip(blurred[:, 0].mean(axis=2), plain[:, 0].mean(axis=2)):
        assert np.corrcoef(a, b)[0, 1] > 0.999


def test_a_shipped_model_is_a_warm_start(tmp_path):
    # --init-from MODEL.onnx: the ONNX initializers (aliases included) become the start weights, checked
    # against the graph's own output; a model of another layout is refused by name
    torch.manual_seed(5)
    cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4,
                              chain_dilations=(20, 30), chain_width=4)
    res = general.train(_tiny_cfg(max_epochs=1, arch=cfg.to_dict()), None, log=lambda s: None)
    out = tmp_path / "m.onnx"
    general.export(res, out, "python -m trainer.general train ...")
    start = general.train(_tiny_cfg(max_epochs=0, arch=cfg.to_dict(), init_from=str(out)), None,
                          log=lambda s: None)
    for k, v in res.model.state_dict().items():
        torch.testing.assert_close(start.model.state_dict()[k], v)
    other = gnets.GeneralConfig(filters=(8, 8, 16), kernels=(5, 5, 3), out_kernel=3, film_hidden=4)
    with pytest.raises(SystemExit, match="m.onnx"):
        general.onnx_start(out, other)


def test_the_exported_graph_lays_the_windows_side_by_side_and_relayout_keeps_the_function(tmp_path):
    # the export runs the network with the windows along the width after the first convolution
    # (trainer.nets.general.SideBySide): the same output for any number of windows, torch and onnxruntime;
    # relayout turns a model exported the plain way (as before session 8) into that graph, card and all
    import onnx
    import warnings

    torch.manual_seed(7)
    cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4,
                              chain_dilations=(20,), chain_width=4)
    net = gnets.GeneralCAE(cfg).eval()
    with torch.no_grad():  # a FiLM and a chain that do something
        for p in list(net.film.parameters()) + list(net.chain.parameters()):
            torch.nn.init.normal_(p, std=0.3)
    x = torch.from_numpy(gdata.generate(gdata.SceneRanges(), 7, seed=3)[0])
    with torch.no_grad():
        for n in (1, 3, 7):
            torch.testing.assert_close(net.run(x[:n], side_by_side=True), net(x[:n]), atol=1e-6, rtol=0)
    res = general.GeneralResult(net, _tiny_cfg(arch=cfg.to_dict()), [{"epoch": 0, "train_loss": 0.1, "val_loss": 0.1,
                                "val_row_error": 0.1, "lr": 1e-3, "seconds": 1}], 0.1, 0, 1.0, "test")
    new = tmp_path / "new.onnx"
    card = general.export(res, new, "python -m trainer.general train ...")
    assert card["graph_layout"] == general.GRAPH_LAYOUT
    def transposes(path) -> int:
        return sum(n.op_type == "Transpose" for n in onnx.load(str(path)).graph.node)

    n_side = transposes(new)
    m = models.load_onnx(new)
    with torch.no_grad():
        want = net(x).numpy()
    for n in (1, 5, 7):
        np.testing.assert_allclose(m.run(x[:n].numpy()), want[:n], atol=1e-5)
    # a model in the old layout: plain export of the network itself, the same metadata
    old = tmp_path / "old.onnx"
    proto = onnx.load(str(new))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(net, (x[:2],), str(old), input_names=["input"], output_names=["output"],
                          dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}}, opset_version=17, dynamo=False)
    plain = onnx.load(str(old))
    assert transposes(old) < n_side  # the side-by-side graph transposes the windows and the FiLM terms
    plain.metadata_props.extend(proto.metadata_props)
    onnx.save(plain, str(old))
    saved = json.loads(new.with_suffix(".json").read_text())
    del saved["graph_layout"]
    old.with_suffix(".json").write_text(json.dumps(saved))
    assert general.relayout(old) <= 1e-5
    assert transposes(old) == n_side
    assert json.loads(old.with_suffix(".json").read_text())["graph_layout"] == general.GRAPH_LAYOUT
    relaid = models.load_onnx(old)
    assert relaid.info.card["graph_layout"] == general.GRAPH_LAYOUT  # the embedded card too
    np.testing.assert_allclose(relaid.run(x.numpy()), want, atol=1e-5)
    with pytest.raises(SystemExit, match="not a scene-general model"):
        bare = onnx.load(str(old))
        del bare.metadata_props[:]
        onnx.save(bare, str(tmp_path / "bare.onnx"))
        general.relayout(tmp_path / "bare.onnx")


def _tiny_export(path, seed: int):
    """A one-epoch tiny general model exported to ``path`` (the card beside it)."""
    torch.manual_seed(seed)
    cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4)
    res = general.train(_tiny_cfg(max_epochs=1, arch=cfg.to_dict()), None, log=lambda s: None)
    general.export(res, path, "python -m trainer.general train ...")
    return path


def test_annotate_sets_a_card_key_in_the_file_and_the_embedded_copy_only(tmp_path):
    import onnx

    out = _tiny_export(tmp_path / "m.onnx", 2)
    graph_before = onnx.load(str(out)).graph.SerializeToString()
    general.annotate(out, "chip_check_waiver_update", "2026-12-21: re-measured")
    assert json.loads(out.with_suffix(".json").read_text())["chip_check_waiver_update"] == "2026-12-21: re-measured"
    m = models.load_onnx(out)
    assert m.info.card["chip_check_waiver_update"] == "2026-12-21: re-measured"
    assert onnx.load(str(out)).graph.SerializeToString() == graph_before  # weights and graph untouched
    bare = onnx.load(str(out))
    del bare.metadata_props[:]
    onnx.save(bare, str(tmp_path / "bare.onnx"))
    (tmp_path / "bare.json").write_text("{}")
    with pytest.raises(SystemExit, match="no embedded card"):
        general.annotate(tmp_path / "bare.onnx", "k", "v")


def test_retag_copies_a_model_into_another_family_with_the_same_function(tmp_path):
    import onnx

    src = _tiny_export(tmp_path / "cae-general-low.onnx", 3)
    dst = tmp_path / "cae-fast-low.onnx"
    general.retag(src, dst, "cae-fast-low", "cae-general-fast", "python -m trainer.general train --topology ...",
                  note="the weights of src")
    a, b = models.load_onnx(src), models.load_onnx(dst)
    assert (a.info.topology, b.info.topology) == ("cae-general", "cae-general-fast")
    card = json.loads(dst.with_suffix(".json").read_text())
    for c in (card, b.info.card):  # the file and the embedded copy
        assert (c["name"], c["topology"], c["retagged"]) == ("cae-fast-low", "cae-general-fast", "the weights of src")
        assert c["reproduce"] == "python -m trainer.general train --topology ..."
    assert card["chip_check"] == json.loads(src.with_suffix(".json").read_text())["chip_check"]
    assert onnx.load(str(dst)).graph.SerializeToString() == onnx.load(str(src)).graph.SerializeToString()
    x = np.random.default_rng(0).standard_normal((2, 2, 256, 16)).astype(np.float32)
    x[:, 1] = np.log10(2.0)
    assert np.array_equal(a.run(x), b.run(x))
    with pytest.raises(SystemExit, match="--topology"):
        general.retag(src, tmp_path / "x.onnx", "x", "cae2", "python ...")


def test_export_topology_joins_the_fast_family(tmp_path):
    torch.manual_seed(4)
    cfg = gnets.GeneralConfig(filters=(8, 8, 8), kernels=(5, 5, 3), out_kernel=3, film_hidden=4)
    ckpt = tmp_path / "c.pt"
    general.train(_tiny_cfg(max_epochs=1, arch=cfg.to_dict()), ckpt, log=lambda s: None)
    out = tmp_path / "cae-fast-mid.onnx"
    assert general.main(["export", str(ckpt), str(out), "--topology", "cae-general-fast"]) == 0
    assert models.load_onnx(out).info.topology == "cae-general-fast"
    assert json.loads(out.with_suffix(".json").read_text())["topology"] == "cae-general-fast"
    info, _ = models.choose_model(LinkParams(exposure_us=400.0), topology="cae-general-fast", models_dir=tmp_path)
    assert info.path == out
