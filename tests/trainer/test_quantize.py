"""Static int8 quantisation (issue 8): quantised models agree with their float originals.

The bar: hard chip decisions (mean output over each chip's central rows, as
the shipped-model check decides them) of the int8 model equal those of its
float original for at least 99.9 % of at least 20,000 chips of fresh synthetic
windows of the model's exposure, at 20 dB camera-domain SNR.
"""

import json
from pathlib import Path

import onnx
import pytest

from receiver.equalizers import models
from trainer import quantize

MODELS = Path(__file__).resolve().parents[2] / "models"
QUANTISED = sorted(p.stem for p in MODELS.glob("*-int8_*.onnx"))


def test_some_quantised_model_is_shipped():
    assert "cae1d-int8_444us" in QUANTISED


@pytest.mark.parametrize("name", QUANTISED)
def test_shipped_quantised_model_agrees_with_float_original(name):
    card = json.loads((MODELS / f"{name}.json").read_text())
    float_path = MODELS / card["float_model"]
    q = models.load_onnx(MODELS / f"{name}.onnx")
    f = models.load_onnx(float_path)
    assert q.info.topology == f"{f.info.topology}-int8"
    assert q.info.exposure_us == f.info.exposure_us
    ag = quantize.chip_agreement(float_path, MODELS / f"{name}.onnx", n_chips=20_000, snr_db=20.0, seed=4321)
    assert ag["chips"] >= 20_000
    assert ag["agreement"] >= 0.999, f"{name}: {ag['chips'] - ag['agree']} of {ag['chips']} chip decisions differ"


def test_quantize_file_makes_a_per_channel_qdq_model(tmp_path):
    src = MODELS / "cae1d_444us.onnx"
    dst = quantize.quantize_file(src, tmp_path / "cae1d-int8_444us.onnx", n_calib=128)
    proto = onnx.load(str(dst))
    ops = [n.op_type for n in proto.graph.node]
    assert "QuantizeLinear" in ops and "DequantizeLinear" in ops and "Conv" in ops
    inits = {i.name: i for i in proto.graph.initializer}
    # per-channel weights: some DequantizeLinear has a scale vector (one per output channel)
    vector_scales = [n for n in proto.graph.node if n.op_type == "DequantizeLinear"
                     and n.input[1] in inits and len(inits[n.input[1]].dims) == 1 and inits[n.input[1]].dims[0] > 1]
    assert vector_scales
    m = models.load_onnx(dst)  # still an occ-rx model: float (N, 1, 256, 16) in and out
    assert m.info.topology == "cae1d-int8" and m.info.exposure_us == 444.0
    ag = quantize.chip_agreement(src, dst, n_chips=20_000, snr_db=20.0, seed=99)
    assert ag["agreement"] >= 0.999


def test_quantize_refuses_a_quantised_model(tmp_path):
    with pytest.raises(ValueError, match="only float CAE"):
        quantize.quantize_file(MODELS / "cae1d-int8_444us.onnx", tmp_path / "x.onnx", n_calib=8)


def test_calibration_windows_cross_source_edges_like_the_receivers_windows():
    import numpy as np

    w = quantize.calibration_windows(444.0, 200)
    assert w.shape == (200, 1, 256, 16) and w.dtype == np.float32 and np.isfinite(w).all()
    prof = w[:, 0].mean(axis=2)  # (n, rows)
    # an edge window: a run of dark rows (its lowest values) at the top or the bottom
    dark = prof < prof.min(axis=1, keepdims=True) + 0.25 * (prof.max(axis=1, keepdims=True) - prof.min(axis=1, keepdims=True))
    edge = dark[:, :8].all(axis=1) | dark[:, -8:].all(axis=1)
    assert 0.15 < edge.mean() < 0.45  # about 30 % (runs of 1..60 rows; those of 8 or more are counted)
    plain = quantize.calibration_windows(444.0, 200, edge_fraction=0.0)
    d2 = plain[:, 0].mean(axis=2)
    dark2 = d2 < d2.min(axis=1, keepdims=True) + 0.25 * (d2.max(axis=1, keepdims=True) - d2.min(axis=1, keepdims=True))
    assert (dark2[:, :8].all(axis=1) | dark2[:, -8:].all(axis=1)).mean() < 0.1


@pytest.mark.parametrize("name", [n for n in QUANTISED if n.startswith("cae1d")])
def test_quantised_cards_record_edge_calibration(name):
    card = json.loads((MODELS / f"{name}.json").read_text())
    assert "crossing a source's edge" in card["quantization"]["calibration"]
