"""Static int8 quantisation of an occ-rx CAE with onnxruntime (QDQ, per-channel weights): the library part.

``quantize_file`` writes the int8 model, ``calibration_windows`` makes the synthetic windows its
activation ranges are calibrated on, ``chip_agreement`` compares the hard chip decisions of a
float and an int8 model.  ``trainer.quantize`` (the shipped models' command) and
``trainer.general`` (the scene-general CAE) both build on it; it sits beside ``trainer.export``
in the stack and imports no orchestration.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from receiver.equalizers.models import load_onnx, read_info
from receiver.equalizers.windows import zscore

from . import data
from .generator import generate

CALIBRATION_EDGE_FRACTION = 0.3  # share of calibration windows that cross a source's edge (as in training)
CALIBRATION_EDGE_ROWS = 60
# Weights in 7 bits ([-64, 63]): on an x86 CPU without VNNI, onnxruntime's int8 convolutions multiply
# with AVX2's vpmaddubsw, which adds two u8 x s8 products into an int16 and saturates there when the
# weights use all 8 bits (255 * 127 * 2 > 32767).  That made the same int8 model give other outputs on
# such a CPU than on a VNNI one or an ARM one, and lose packets.  With 7 bits (255 * 64 * 2 < 32767) the
# sum cannot saturate, and the outputs are the same on every CPU (docs/speed.md, "int8 and the CPU").
REDUCE_RANGE = True


def weights_note(per_channel: bool = True) -> str:
    """How the weights are quantised, for the model's metadata and card."""
    return (("int8 per output channel" if per_channel else "int8")
            + (", 7-bit range (reduce_range: no int16 saturation on x86 CPUs without VNNI)" if REDUCE_RANGE else ""))


def calibration_windows(exposure_us: float, n: int = 512, snr_db: tuple[float, float] = (0.0, 40.0),
                        seed: int = 2024, row_period_us: float = 18.904, symbol_us: float = 94.5,
                        edge_fraction: float = CALIBRATION_EDGE_FRACTION,
                        edge_rows: int = CALIBRATION_EDGE_ROWS) -> np.ndarray:
    """``n`` z-scored (n, 1, 256, 16) float32 windows of the paper's generator, camera-domain SNR over ``snr_db``.

    ``edge_fraction`` of them cross a source's edge (``trainer.data.edge_augment``: dark rows at
    the top or bottom), as the receiver's first and last windows do: calibrated without them,
    the activation ranges clip there and the int8 model lost packets ending near the edge.
    """
    cfg = data.make_config(exposure_us, row_period_us, symbol_us, snr_db, "camera")
    x, _ = generate(cfg, n, seed=seed)
    z = zscore(x)
    if edge_fraction > 0:
        z, _ = data.edge_augment(z, np.random.default_rng(seed + 7), edge_fraction, edge_rows)
    return z


class _Reader(CalibrationDataReader):
    """The calibration windows, ``batch`` at a time, as onnxruntime's calibration asks for them."""

    def __init__(self, windows: np.ndarray, input_name: str, batch: int = 32):
        self._windows, self._name, self._batch = windows, input_name, batch
        self._it = iter(range(0, len(windows), batch))

    def get_next(self):
        i = next(self._it, None)
        return None if i is None else {self._name: self._windows[i : i + self._batch]}


def quantize_file(src: str | Path, dst: str | Path, n_calib: int = 512, seed: int = 2024,
                  per_channel: bool = True, windows: np.ndarray | None = None) -> Path:
    """Quantise ``src`` (a float occ-rx CAE) to ``dst``; metadata copied, topology renamed ``<topology>-int8``.

    ``windows``: the calibration inputs, for a model whose input is not one exposure's windows (the
    scene-general CAE, ``trainer.general``); default: :func:`calibration_windows` of its exposure.
    """
    src, dst = Path(src), Path(dst)
    info = read_info(src)
    if info.topology == "mlp" or info.topology.endswith("-int8"):
        raise ValueError(f"{src}: only float CAE models are quantised here (topology {info.topology})")
    if windows is None:
        windows = calibration_windows(info.exposure_us, n_calib, info.train_snr_db or (0.0, 40.0), seed,
                                      info.row_period_us, info.symbol_us)
    n_calib = len(windows)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), _Reader(windows, "input"), quant_format=QuantFormat.QDQ,
                        per_channel=per_channel, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, reduce_range=REDUCE_RANGE)
    q = onnx.load(str(dst))
    meta = {p.key: p.value for p in onnx.load(str(src)).metadata_props}
    meta["topology"] = f"{info.topology}-int8"
    meta["quantization"] = json.dumps({"format": "QDQ", "weights": weights_note(per_channel),
                                       "activations": "int8 per tensor", "calibration": "MinMax",
                                       "calibration_windows": n_calib, "calibration_seed": seed,
                                       "calibration_edge_fraction": CALIBRATION_EDGE_FRACTION,
                                       "float_model": src.name})
    del q.metadata_props[:]
    for k, v in meta.items():
        e = q.metadata_props.add()
        e.key, e.value = k, v
    onnx.save(q, str(dst))
    return dst


def chip_agreement(float_path: str | Path, quant_path: str | Path, n_chips: int = 20_000, snr_db: float = 20.0,
                   seed: int = 999) -> dict:
    """Hard chip decisions of the two models on the same fresh synthetic windows (camera-domain ``snr_db``).

    Returns chips compared, how many decisions agree, and each model's errors against the truth.
    """
    fm, qm = load_onnx(float_path), load_onnx(quant_path)
    cfg = data.make_config(fm.info.exposure_us, fm.info.row_period_us, fm.info.symbol_us, (snr_db, snr_db), "camera")
    chips = agree = ferr = qerr = 0
    k = 0
    while chips < n_chips:
        x, _, truth = data.generate_with_truth(cfg, 200, seed=seed + k)
        z = zscore(x)
        fd, tru = data.chip_decisions(fm.run(z), truth)
        qd, _ = data.chip_decisions(qm.run(z), truth)
        chips += int(fd.size)
        agree += int((fd == qd).sum())
        ferr += int((fd != tru).sum())
        qerr += int((qd != tru).sum())
        k += 1
    return {"chips": chips, "agree": agree, "agreement": agree / chips, "float_errors": ferr, "int8_errors": qerr,
            "snr_db": snr_db, "snr_domain": "camera", "seed": seed}
