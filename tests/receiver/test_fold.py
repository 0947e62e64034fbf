"""The constant-ESR fold of the scene-general CAE (``receiver.equalizers.fold``): the edited graph
gives the shipped graph's outputs, onnxruntime really folds the FiLM out of it, a batch of mixed
ESRs and a graph that is not a general CAE keep the shipped graph, and a copy that disagrees is
refused with a warning.  Real parts: the shipped ONNX models through onnxruntime; ``onnx`` (the
receiver's test extra) only to read onnxruntime's optimized graph back.
"""

from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest

from receiver.equalizers import models
from receiver.equalizers.fold import FoldError, fold_constant_esr

MODELS = Path(__file__).resolve().parents[2] / "models"


def _general_paths() -> list[Path]:
    found = sorted(MODELS.glob("cae-general*.onnx"))
    if not found:
        pytest.fail("the shipped scene-general models (models/cae-general*.onnx) are missing")
    return found


def _windows(n: int, esr: float | list[float], seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, 2, 256, 16)).astype(np.float32)
    rows = np.arange(256)
    x[:, 0] += 1.5 * np.where((rows // 5) % 2 == 0, 1.0, -1.0)[None, :, None].astype(np.float32)
    x[:, 1] = np.log10(np.asarray(esr, np.float32)).reshape(-1, 1, 1) if isinstance(esr, list) else np.log10(esr)
    return x


def _optimized_ops(model: bytes | str, tmp_path: Path, name: str) -> Counter:
    o = ort.SessionOptions()
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED  # portable ops
    o.optimized_model_filepath = str(tmp_path / f"{name}.onnx")
    o.log_severity_level = 3
    ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])
    return Counter(n.op_type for n in onnx.load(o.optimized_model_filepath).graph.node)


@pytest.mark.parametrize("path", _general_paths(), ids=lambda p: p.stem)
def test_the_folded_graph_gives_the_shipped_outputs(path):
    data = path.read_bytes()
    ref = models._session_from_bytes(data, 1)
    name = ref.get_inputs()[0].name
    lo, hi = models.read_info(path).general["trained"]["esr"]
    for esr in (lo, float(np.sqrt(lo * hi)), hi):
        x = _windows(6, esr, seed=int(esr * 10))
        folded = models._session_from_bytes(fold_constant_esr(data, float(np.float32(np.log10(esr)))), 1)
        a, b = ref.run(None, {name: x})[0], folded.run(None, {name: x})[0]
        assert a.shape == b.shape
        assert np.isfinite(b).all()
        # float32 rounding only: the shipped graph's ReduceMean sums 4,096 copies of the value (its
        # mean is off by a few ulps), the folded one uses the value itself
        assert float(np.abs(a - b).max()) < models.OnnxModel.FOLD_TOLERANCE, f"{path.name} at ESR {esr:g}"
        sure = np.abs(a - 0.5) > models.OnnxModel.FOLD_TOLERANCE
        assert np.array_equal((a > 0.5)[sure], (b > 0.5)[sure])  # the same chip decisions


def test_onnxruntime_folds_the_film_out_of_the_edited_graph(tmp_path):
    path = MODELS / "cae-general-mid.onnx"
    data = path.read_bytes()
    shipped = _optimized_ops(data, tmp_path, "shipped")
    folded = _optimized_ops(fold_constant_esr(data, 0.6), tmp_path, "folded")
    # the shipped graph keeps the FiLM perceptron (Gemm) and its per-channel scale and shift
    assert shipped["Gemm"] >= 1 and shipped["ReduceMean"] == 1
    assert folded["Gemm"] == 0 and folded["ReduceMean"] == 0
    assert folded["Mul"] < shipped["Mul"] and sum(folded.values()) < sum(shipped.values())
    # the convolutions stay, fused with what followed them: the scale and shift went into their weights
    assert folded["Conv"] + folded["FusedConv"] == shipped["Conv"] + shipped["FusedConv"]
    # nothing reads the ESR plane any more, so its slice is gone too: only the window plane is cut out
    # of the input (onnxruntime would otherwise copy both planes, as one Split)
    edited = onnx.load_from_string(fold_constant_esr(data, 0.6))
    assert shipped["Split"] >= 1 and folded["Split"] == 0  # (with the slice left in, the planes stay one Split)
    read = {i for n in edited.graph.node for i in n.input} | {o.name for o in edited.graph.output}
    assert all(any(o in read for o in n.output) for n in edited.graph.node)


def test_a_graph_without_the_esr_plane_is_refused_by_name():
    with pytest.raises(FoldError, match="expected one ReduceMean"):
        fold_constant_esr((MODELS / "cae2_444us.onnx").read_bytes(), 0.5)


def test_the_model_runs_constant_esr_batches_folded_and_mixed_ones_shipped():
    m = models.load_onnx(MODELS / "cae-general-mid.onnx")
    assert m.fold_esr
    ref = models._session_from_bytes(str(m.info.path), 1)
    name = ref.get_inputs()[0].name
    x = _windows(5, 4.0)
    y = m.run(x)
    assert list(m._folded) == [float(np.float32(np.log10(4.0)))]
    assert float(np.abs(y - ref.run(None, {name: x})[0]).max()) < m.FOLD_TOLERANCE
    mixed = _windows(4, [3.2, 3.2, 4.5, 4.5])
    y = m.run(mixed)
    assert len(m._folded) == 1  # no copy for a mixed batch: the shipped graph ran it
    assert np.array_equal(y, ref.run(None, {name: mixed})[0])
    for esr in (3.0, 3.3, 3.6, 3.9, 4.2):  # a link that changes its ESR: the last FOLDED_KEEP stay
        m.run(_windows(2, esr))
    assert len(m._folded) == m.FOLDED_KEEP
    assert next(reversed(m._folded)) == float(np.float32(np.log10(4.2)))


def test_a_disagreeing_copy_is_dropped_with_a_warning(monkeypatch, caplog):
    m = models.load_onnx(MODELS / "cae-general-mid.onnx")
    monkeypatch.setattr(m, "FOLD_TOLERANCE", -1.0)  # no copy can agree to better than nothing
    ref = models._session_from_bytes(str(m.info.path), 1)
    x = _windows(3, 4.0)
    with caplog.at_level(logging.WARNING, logger="receiver.equalizers.models"):
        y = m.run(x)
    assert not m.fold_esr and not m._folded
    assert "running the shipped graph" in caplog.text and "cae-general-mid.onnx" in caplog.text
    assert np.array_equal(y, ref.run(None, {ref.get_inputs()[0].name: x})[0])


def test_a_paper_model_never_tries_to_fold():
    m = models.load_onnx(MODELS / "cae2_444us.onnx")
    assert not m.fold_esr
    x = np.random.default_rng(3).standard_normal((2, 1, 256, 16)).astype(np.float32)
    assert np.isfinite(m.run(x)).all() and not m._folded


@pytest.mark.parametrize("path", _general_paths(), ids=lambda p: p.stem)
def test_the_folded_copy_takes_the_window_plane_alone(path):
    """``window_plane_only``: the folded graph's input is (N, 1, 256, 16), and on the window plane it gives
    exactly what the two-plane folded graph gives on both planes."""
    data = path.read_bytes()
    c = float(np.float32(np.log10(5.0)))
    both = models._session_from_bytes(fold_constant_esr(data, c), 1)
    alone = models._session_from_bytes(fold_constant_esr(data, c, window_plane_only=True), 1)
    assert alone.get_inputs()[0].shape[1:] == [1, 256, 16]
    x = _windows(4, 5.0, seed=9)
    name = both.get_inputs()[0].name
    assert np.array_equal(both.run(None, {name: x})[0], alone.run(None, {name: np.ascontiguousarray(x[:, :1])})[0])


def test_a_graph_whose_input_is_read_twice_keeps_both_planes():
    """The window-plane edit needs the input cut by one Slice; another reader is refused by name."""
    m = onnx.load(str(MODELS / "cae-general-mid.onnx"))
    g = m.graph
    g.node.append(onnx.helper.make_node("Identity", [g.input[0].name], ["echo"]))
    g.output.append(onnx.helper.make_tensor_value_info("echo", onnx.TensorProto.FLOAT, None))
    with pytest.raises(FoldError, match="expected one Slice to read the input"):
        fold_constant_esr(m.SerializeToString(), 0.6, window_plane_only=True)
    fold_constant_esr(m.SerializeToString(), 0.6)  # the two-plane fold still applies


def test_run_at_esr_gives_what_the_two_plane_batch_gives():
    """``OnnxModel.run_at_esr`` (the general equalizer's call): the windows alone and the ESR give the outputs
    of the two-plane batch through the shipped graph (to the fold's tolerance), through a folded copy that
    takes one plane once the ESR has been seen; a model that folds nothing builds the plane itself."""
    m = models.load_onnx(MODELS / "cae-general-high.onnx")
    ref = models._session_from_bytes(str(m.info.path), 1)
    x = _windows(5, 7.0, seed=4)
    key = float(np.float32(np.log10(7.0)))
    first = m.run_at_esr(x[:, :1], key)  # makes the copy
    assert m._folded[key][1] == 1
    again = m.run_at_esr(np.ascontiguousarray(x[:, :1]), key)
    assert np.array_equal(first, again)
    assert float(np.abs(again - ref.run(None, {ref.get_inputs()[0].name: x})[0]).max()) < m.FOLD_TOLERANCE
    m.fold_esr = False
    assert np.array_equal(m.run_at_esr(x[:, :1], key), ref.run(None, {ref.get_inputs()[0].name: x})[0])
    with pytest.raises(ValueError, match="windows must be"):
        m.run_at_esr(x, key)
    with pytest.raises(ValueError, match="not a scene-general model"):
        models.load_onnx(MODELS / "cae2_444us.onnx").run_at_esr(x[:, :1], key)
