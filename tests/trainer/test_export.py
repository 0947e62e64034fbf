"""ONNX export: parity with torch, metadata round trip, and the loader's refusals."""

import json

import numpy as np
import onnx
import pytest
import torch

from receiver.equalizers import models
from receiver.phy.link import LinkParams
from receiver.equalizers.windows import zscore
from trainer import data, export, nets
from trainer.config import TrainConfig, TrainResult


def _result(topology, exposure_us=444.0, val=0.0123, seed=0):
    torch.manual_seed(seed)
    cfg = TrainConfig(topology=topology, exposure_us=exposure_us, pairs=100, epochs=1, snr_db=(5.0, 35.0))
    return TrainResult(nets.build(topology).eval(), [{"epoch": 0, "train_loss": 0.02, "val_loss": val,
                                                            "seconds": 1.0}], val, 0, 1, 1.5, "test", cfg)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    out = {}
    for i, (topo, exp) in enumerate((("cae2", 444.0), ("cae3", 161.0), ("mlp", 312.0))):
        res = _result(topo, exp, seed=i)
        path = d / f"{topo}_{exp:g}us.onnx"
        export.export_trained(res, path, version="test-1")
        out[topo] = (res, path)
    return d, out


@pytest.mark.parametrize("topology", ["cae2", "cae3"])
def test_onnxruntime_matches_torch_on_random_and_synthetic_inputs(exported, topology):
    _, out = exported
    res, path = out[topology]
    m = models.load_onnx(path)
    rng = np.random.default_rng(1)
    x_rand = rng.standard_normal((5, 1, 256, 16)).astype(np.float32)
    x_syn, _ = data.generator.generate(data.make_config(res.config.exposure_us, snr_db=(0.0, 30.0)), 7, seed=2)
    for x in (x_rand, zscore(x_syn)):
        with torch.no_grad():
            ref = res.model(torch.from_numpy(x)).numpy()
        got = m.run(x)
        assert got.shape == x.shape
        np.testing.assert_allclose(got, ref, atol=1e-5, rtol=0)


def test_mlp_export_takes_columns_and_matches_torch(exported):
    _, out = exported
    res, path = out["mlp"]
    m = models.load_onnx(path)
    assert m.info.input_shape == ("N", 1, "L")
    x = np.random.default_rng(3).standard_normal((3, 1, 700)).astype(np.float32)
    with torch.no_grad():
        padded = torch.nn.functional.pad(torch.from_numpy(x), (249, 250))  # 'same': row k centred at tap 249
        ref = res.model(padded).numpy()
    np.testing.assert_allclose(m.run(x), ref, atol=1e-5, rtol=0)


def test_batch_axis_is_dynamic(exported):
    _, out = exported
    m = models.load_onnx(out["cae2"][1])
    for n in (1, 2, 9):
        assert m.run(np.zeros((n, 1, 256, 16), np.float32)).shape == (n, 1, 256, 16)
    assert m.run(np.zeros((0, 1, 256, 16), np.float32)).shape == (0, 1, 256, 16)


def test_metadata_round_trips(exported):
    _, out = exported
    res, path = out["cae3"]
    proto = onnx.load(str(path))
    assert proto.opset_import[0].version >= 17
    info = models.load_onnx(path).info
    assert (info.exposure_us, info.row_period_us, info.symbol_us) == (161.0, 18.904, 94.5)
    assert info.topology == "cae3" and info.params == 114_689 and info.version == "test-1"
    assert info.train_snr_db == (5.0, 35.0) and info.snr_domain == "camera"
    assert info.val_loss == pytest.approx(0.0123)
    assert info.esr == pytest.approx(161.0 / 94.5)
    assert info.card["scene"]["exposure_us"] == 161.0
    assert json.loads(path.with_suffix(".json").read_text()) == info.card


def test_run_refuses_wrong_shapes_and_nan(exported):
    m = models.load_onnx(exported[1]["cae2"][1])
    with pytest.raises(ValueError, match=r"\(N, 1, 256, 16\)"):
        m.run(np.zeros((2, 1, 128, 16), np.float32))
    x = np.zeros((1, 1, 256, 16), np.float32)
    x[0, 0, 3, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        m.run(x)


def test_standardize_option_is_the_documented_zscore(exported):
    m = models.load_onnx(exported[1]["cae2"][1])
    x = np.random.default_rng(5).uniform(0.2, 0.9, (3, 1, 256, 16)).astype(np.float32)
    np.testing.assert_allclose(m.run(x, standardize=True), m.run(zscore(x)), atol=1e-6)


def test_corrupt_file_is_refused_naming_it(tmp_path, exported):
    bad = tmp_path / "broken.onnx"
    bad.write_bytes(exported[1]["cae2"][1].read_bytes()[:5000])
    with pytest.raises(models.ModelError, match="broken.onnx"):
        models.load_onnx(bad)
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a model")
    with pytest.raises(models.ModelError, match="junk.onnx"):
        models.load_onnx(junk)
    with pytest.raises(models.ModelError, match="no such model file"):
        models.load_onnx(tmp_path / "absent.onnx")


def test_wrong_input_shape_is_refused(tmp_path):
    class Half(torch.nn.Module):
        def forward(self, x):
            return torch.sigmoid(x)

    path = tmp_path / "half.onnx"
    torch.onnx.export(Half(), (torch.zeros(1, 1, 128, 16),), str(path), input_names=["input"],
                      output_names=["output"], dynamic_axes={"input": {0: "batch"}}, opset_version=17, dynamo=False)
    proto = onnx.load(str(path))
    for k, v in {"exposure_us": "444", "row_period_us": "18.904", "symbol_us": "94.5", "topology": "cae2"}.items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(proto, str(path))
    with pytest.raises(models.ModelError, match=r"half.onnx: input shape .*128.*not \(N, 1, 256, 16\)"):
        models.load_onnx(path)


def test_model_without_metadata_is_refused(tmp_path, exported):
    path = tmp_path / "bare.onnx"
    proto = onnx.load(str(exported[1]["cae2"][1]))
    del proto.metadata_props[:]
    onnx.save(proto, str(path))
    with pytest.raises(models.ModelError, match="bare.onnx: not an occ-rx model"):
        models.load_onnx(path)


def test_available_models_and_choose_model(exported, tmp_path, monkeypatch):
    d, _ = exported
    (d / "junk.onnx").write_bytes(b"nope")  # skipped by the listing
    found = models.available_models(d)
    assert [(m.topology, m.exposure_us) for m in found] == [("cae2", 444.0), ("cae3", 161.0), ("mlp", 312.0)]
    monkeypatch.setenv("OCC_RX_MODELS", str(d))
    assert len(models.available_models()) == 3
    info, warn = models.choose_model(LinkParams(exposure_us=430.0), topology="cae2")
    assert info.exposure_us == 444.0 and warn is None
    info, warn = models.choose_model(LinkParams(exposure_us=200.0), topology="cae2")
    assert info.exposure_us == 444.0 and "10 %" in warn and "cae2_444us.onnx" in warn
    with pytest.raises(models.ModelError, match="no cae9 model"):
        models.choose_model(LinkParams(), topology="cae9")
    (d / "junk.onnx").unlink()


def test_choose_model_picks_nearest_esr_among_shipped():
    shipped = models.available_models()
    cae2 = [m for m in shipped if m.topology == "cae2"]
    if len(cae2) < 2:
        pytest.skip("needs at least two shipped cae2 models")
    for m in cae2:
        got, warn = models.choose_model(m.link.with_exposure(m.exposure_us * 1.02), topology=m.topology)
        assert got.exposure_us == m.exposure_us and warn is None


def test_mlp_equalizer_runs_the_exported_mlp_on_a_roi(exported):
    from receiver.types import RoiSignal
    from receiver.equalizers.mlp import MlpEqualizer

    m = models.load_onnx(exported[1]["mlp"][1])
    eq = MlpEqualizer(m)
    px = np.random.default_rng(0).uniform(0.2, 0.8, (900, 16)).astype(np.float32)
    valid = np.ones(900, bool)
    valid[:10] = False
    e = eq.equalize(RoiSignal(px, 0, LinkParams(), valid))
    assert e.values.shape == (900,) and np.isfinite(e.values).all() and not e.valid[:10].any() and e.valid[10:].all()
    flat = eq.equalize(RoiSignal(np.ones((300, 16), np.float32), 0, LinkParams()))
    assert not flat.valid.any() and flat.warnings
    with pytest.raises(ValueError, match="needs an mlp model"):
        MlpEqualizer(models.load_onnx(exported[1]["cae2"][1]))
