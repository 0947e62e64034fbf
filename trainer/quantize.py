"""Static int8 quantisation of a shipped CAE with onnxruntime (QDQ, per-channel weights).

The activations' ranges are calibrated on synthetic windows of the model's own
exposure (``trainer.generator``, z-scored as the receiver z-scores them, SNR
drawn over the model's training range), the weights are quantised per output
channel.  The result keeps the float model's input and output ((N, 1, 256, 16)
float32: QuantizeLinear/DequantizeLinear sit inside the graph), its metadata
with the topology renamed ``<topology>-int8``, and a JSON card that records the
quantisation and the measured agreement of its chip decisions with the float
original's.  The receiver selects it with ``--equalizer <topology>-int8``.

    python -m trainer.quantize models/cae1d_444us.onnx      # -> models/cae1d-int8_444us.onnx + .json

int8 pays where the CPU has int8 dot-product instructions (x86 VNNI, the Pi 5's
Cortex-A76 with ARMv8.2 dot product); on the Pi 4's Cortex-A72 it may not:
measure (benchmarks/speed.py, docs/speed.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from receiver.equalizers.models import load_onnx, read_info
from receiver.equalizers.windows import zscore

from . import check, data
from .generator import generate

AGREEMENT_BAR = 0.999
BARRED_SNRS = ("20dB", "30dB")  # where the agreement bar applies (see main)


CALIBRATION_EDGE_FRACTION = 0.3  # share of calibration windows that cross a source's edge (as in training)
CALIBRATION_EDGE_ROWS = 60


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
                  per_channel: bool = True) -> Path:
    """Quantise ``src`` (a float occ-rx CAE) to ``dst``; metadata copied, topology renamed ``<topology>-int8``."""
    src, dst = Path(src), Path(dst)
    info = read_info(src)
    if info.topology == "mlp" or info.topology.endswith("-int8"):
        raise ValueError(f"{src}: only float CAE models are quantised here (topology {info.topology})")
    windows = calibration_windows(info.exposure_us, n_calib, info.train_snr_db or (0.0, 40.0), seed,
                                  info.row_period_us, info.symbol_us)
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), _Reader(windows, "input"), quant_format=QuantFormat.QDQ,
                        per_channel=per_channel, activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
    q = onnx.load(str(dst))
    meta = {p.key: p.value for p in onnx.load(str(src)).metadata_props}
    meta["topology"] = f"{info.topology}-int8"
    meta["quantization"] = json.dumps({"format": "QDQ", "weights": "int8 per channel" if per_channel else "int8",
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


def make_quantized(src: str | Path, dst: str | Path | None = None, n_calib: int = 512) -> dict:
    """Quantise, measure, and write the card beside ``dst``; returns the card."""
    src = Path(src)
    if dst is None:
        topo, rest = src.stem.split("_", 1)
        dst = src.with_name(f"{topo}-int8_{rest}.onnx")
    dst = Path(dst)
    t0 = time.monotonic()
    quantize_file(src, dst, n_calib)
    card = json.loads(src.with_suffix(".json").read_text())
    card["name"] = dst.stem
    card["topology"] = f"{card['topology']}-int8"
    card["float_model"] = src.name
    card["quantization"] = {"tool": "onnxruntime.quantization.quantize_static", "format": "QDQ",
                            "weights": "int8, per output channel", "activations": "int8, per tensor, MinMax",
                            "calibration": f"{n_calib} synthetic windows of the model's exposure, z-scored, "
                                           f"SNR {card['data']['snr_db']} dB camera domain, "
                                           f"{100 * CALIBRATION_EDGE_FRACTION:.0f} % crossing a source's edge "
                                           f"(1..{CALIBRATION_EDGE_ROWS} dark rows)",
                            "seconds": round(time.monotonic() - t0, 1)}
    card["agreement"] = {f"{s:g}dB": chip_agreement(src, dst, snr_db=s) for s in (10.0, 20.0, 30.0)}
    card["chip_check"] = check.chip_check(dst)
    card["reproduce"] = f"python -m trainer.quantize {src.relative_to(src.parent.parent) if src.is_absolute() else src}"
    dst.with_suffix(".json").write_text(json.dumps(card, indent=2) + "\n")
    return card


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.quantize",
                                description="Static int8 (QDQ, per-channel) quantisation of shipped CAE models, "
                                            "checked against their float originals.")
    p.add_argument("models", nargs="+", help="float ONNX models, e.g. models/cae1d_444us.onnx")
    p.add_argument("--calibration-windows", type=int, default=512)
    a = p.parse_args(argv)
    bad = 0
    for m in a.models:
        card = make_quantized(m, n_calib=a.calibration_windows)
        ag, low = card["agreement"]["20dB"], card["agreement"]["10dB"]
        # the bar holds where chips are decided reliably (20 and 30 dB); at 10 dB both models err on
        # about 1 % of the chips and the marginal ones flip either way: reported, not barred
        ok = all(card["agreement"][k]["agreement"] >= AGREEMENT_BAR for k in BARRED_SNRS)
        bad += not ok
        print(f"{card['name']}: chip decisions agree with {card['float_model']} on {ag['agree']}/{ag['chips']} chips "
              f"at 20 dB ({ag['agreement']:.5f}); at 10 dB {low['agreement']:.5f} (errors against the truth: "
              f"float {low['float_errors']}, int8 {low['int8_errors']}); chip check {card['chip_check']['errors']}/"
              f"{card['chip_check']['chips']} errors at 30 dB{'' if ok else '  BELOW THE 99.9 % BAR'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
