"""receiver.tools.onnx_outputs, which the aarch64 check uses to compare onnxruntime's outputs on the
shipped models between this machine and the emulated one."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from receiver.tools import onnx_outputs

MODELS = Path(__file__).resolve().parents[2] / "models"


def _saved(tmp_path: Path) -> Path:
    d = tmp_path / "models"
    d.mkdir()
    for name in ("mlp_444us.onnx", "cae1d-lite-int8_444us.onnx"):  # a float and an int8 model, both small
        shutil.copy(MODELS / name, d / name)
    out = tmp_path / "a.npz"
    assert onnx_outputs.main(["save", str(out), "--models", str(d)]) == 0
    return out


def test_same_machine_compares_equal_and_counts_models(tmp_path, capsys):
    a = _saved(tmp_path)
    assert "2 models," in capsys.readouterr().out  # the machine string is not a model
    b = tmp_path / "b.npz"
    shutil.copy(a, b)
    assert onnx_outputs.main(["compare", str(a), str(b)]) == 0
    out = capsys.readouterr().out
    assert "mlp_444us" in out and "cae1d-lite-int8_444us" in out
    assert "2 models compared; largest difference 0" in out


def _with(a: Path, path: Path, **changes) -> Path:
    z = dict(np.load(a))
    z.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del z[k]
    np.savez(path, **z)
    return path


def test_a_difference_over_the_tolerance_fails_and_names_the_model(tmp_path, capsys):
    a = _saved(tmp_path)
    y = np.load(a)["mlp_444us"].copy()
    small = _with(a, tmp_path / "small.npz", mlp_444us=y + 3e-6)  # float32 rounding's size: passes
    assert onnx_outputs.main(["compare", str(a), str(small)]) == 0
    y.flat[0] += 0.01
    big = _with(a, tmp_path / "big.npz", mlp_444us=y)
    capsys.readouterr()
    assert onnx_outputs.main(["compare", str(a), str(big)]) == 1
    assert "differ by more than 0.0001: mlp_444us" in capsys.readouterr().err
    assert onnx_outputs.main(["compare", str(a), str(big), "--tol", "0.1"]) == 0


def test_nan_and_a_missing_model_fail(tmp_path, capsys):
    a = _saved(tmp_path)
    y = np.load(a)["mlp_444us"].copy()
    y.flat[3] = np.nan
    assert onnx_outputs.main(["compare", str(a), str(_with(a, tmp_path / "nan.npz", mlp_444us=y))]) == 1
    capsys.readouterr()
    gone = _with(a, tmp_path / "gone.npz", **{"cae1d-lite-int8_444us": None})
    assert onnx_outputs.main(["compare", str(a), str(gone)]) == 1
    assert "only on one side: cae1d-lite-int8_444us" in capsys.readouterr().out
