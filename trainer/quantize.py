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
import time
from pathlib import Path

from . import check
from .int8 import (CALIBRATION_EDGE_FRACTION, CALIBRATION_EDGE_ROWS, calibration_windows,
                   chip_agreement, quantize_file, weights_note)

__all__ = ["AGREEMENT_BAR", "BARRED_SNRS", "calibration_windows", "chip_agreement", "make_quantized", "main",
           "quantize_file"]

AGREEMENT_BAR = 0.999
BARRED_SNRS = ("20dB", "30dB")  # where the agreement bar applies (see main)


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
                            "weights": weights_note(),
                            "activations": "int8, per tensor, MinMax",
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
