"""What folding the ESR's FiLM into the convolutions buys (issue 12, the 10x speed bar).

A scene-general CAE (``models/cae-general*.onnx``) computes, for every window, a FiLM scale and
shift per channel from the conditioning plane (log10 ESR) and applies them after each hidden
convolution.  The ESR is one number per link, so those are constants of the link: with the plane's
mean replaced by a constant (``receiver.equalizers.fold``, what the receiver runs since session 4),
onnxruntime's own graph optimizer folds the perceptron away and fuses the scale and shift into the
convolutions' weights (its Conv-Mul and Conv-Add fusions).  This script times the shipped graph and
that constant-ESR copy on the same windows, in turns, one thread, and checks that they agree.

    python benchmarks/film_fold.py [--model models/cae-general-mid.onnx] [--esr 4.0] [--windows 5] [--int8]

``--int8`` adds a third row: the constant-ESR copy after onnxruntime's basic optimizer (the FiLM
fused into the convolutions), statically quantised as the shipped int8 models are (QDQ, per-channel
7-bit weights, int8 activations, MinMax on random windows: for timing only), and names the
convolutions that onnxruntime still runs in float.

``--against REV`` adds a row: the constant-ESR copy of the same model file as it was at git revision
REV, timed in the same turns.  ``--against 61604d5`` measures the side-by-side layout of the exported
graph (``trainer.nets.general.SideBySide``, since session 8) against the one-window-per-batch-entry
layout before it: same weights, the same output within float rounding.

Needs the receiver's ``test`` extra (onnx, to list the optimized graph's operators); no torch.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import time
from collections import Counter
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

from receiver.equalizers.fold import fold_constant_esr
from receiver.tools.bench import platform_line

ROOT = Path(__file__).resolve().parents[1]


def session(model: bytes) -> ort.InferenceSession:
    o = ort.SessionOptions()
    o.intra_op_num_threads = o.inter_op_num_threads = 1
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])


def optimized(model: bytes, name: str = "film_fold_optimized.onnx"):
    """The graph as onnxruntime's extended optimizer leaves it (portable ops, no NCHWc)."""
    o = ort.SessionOptions()
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED
    o.optimized_model_filepath = str(Path("/tmp") / name)
    o.log_severity_level = 3
    ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])
    return onnx.load(o.optimized_model_filepath)


def optimized_ops(model: bytes) -> Counter:
    return Counter(n.op_type for n in optimized(model).graph.node)


def quantized(folded: bytes, x: np.ndarray) -> bytes:
    """The constant-ESR graph with its FiLM fused (onnxruntime's basic level), quantised statically."""
    import tempfile

    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.batches = iter([{"input": x}])

        def get_next(self):
            return next(self.batches, None)

    with tempfile.TemporaryDirectory() as tmp:
        basic, pre, out = (str(Path(tmp) / n) for n in ("basic.onnx", "pre.onnx", "int8.onnx"))
        o = ort.SessionOptions()
        o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        o.optimized_model_filepath = basic
        ort.InferenceSession(folded, o, providers=["CPUExecutionProvider"])
        quant_pre_process(basic, pre, skip_symbolic_shape=True)
        quantize_static(pre, out, Reader(), quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
        return Path(out).read_bytes()


def float_convs(model: bytes) -> list[str]:
    """Convolutions that onnxruntime's optimizer leaves in float in a quantised graph."""
    return [n.name for n in optimized(model, "film_fold_int8.onnx").graph.node if n.op_type == "Conv"]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default=str(ROOT / "models" / "cae-general-mid.onnx"))
    p.add_argument("--esr", type=float, default=4.0)
    p.add_argument("--windows", type=int, default=5, help="windows a call (a 1080-row frame at 5 rows a chip: 5)")
    p.add_argument("--runs", type=int, default=300)
    p.add_argument("--int8", action="store_true", help="also time a static int8 copy of the constant-ESR graph")
    p.add_argument("--against", metavar="REV", default=None,
                   help="also time the constant-ESR copy of the model file as it was at this git revision")
    a = p.parse_args()
    shipped = Path(a.model).read_bytes()
    folded = fold_constant_esr(shipped, float(np.float32(np.log10(a.esr))))
    rng = np.random.default_rng(0)
    x = rng.standard_normal((a.windows, 2, 256, 16)).astype(np.float32)
    x[:, 1] = np.log10(a.esr)
    s0, s1 = session(shipped), session(folded)
    name = s0.get_inputs()[0].name
    y0, y1 = s0.run(None, {name: x})[0], s1.run(None, {name: x})[0]
    times: dict[str, list[float]] = {"shipped": [], "constant ESR": []}
    rows = [("shipped", s0), ("constant ESR", s1)]
    if a.int8:
        q = quantized(folded, x)
        rows.append(("int8", session(q)))
        times["int8"] = []
    if a.against:
        rel = Path(a.model).resolve().relative_to(ROOT).as_posix()
        old = subprocess.run(["git", "-C", str(ROOT), "show", f"{a.against}:{rel}"], check=True,
                             capture_output=True).stdout
        before = session(fold_constant_esr(old, float(np.float32(np.log10(a.esr)))))
        rows.append((f"at {a.against}", before))
        times[f"at {a.against}"] = []
    for _ in range(a.runs):  # in turns, so that load changes hit both alike
        for label, s in rows:
            t0 = time.perf_counter()
            s.run(None, {name: x})
            times[label].append(1e3 * (time.perf_counter() - t0))
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{Path(a.model).name}, ESR {a.esr:g}, {a.windows} windows a call, {a.runs} calls each in turns, one thread; "
          f"{platform_line()}")
    print(f"  max |difference| of the outputs: {float(np.abs(y0 - y1).max()):.2e}")
    for k, v in med.items():
        print(f"  {k:13s} median {v:.3f} ms a call")
    print(f"  ratio: {med['shipped'] / med['constant ESR']:.2f}x")
    if a.against:
        yb = rows[-1][1].run(None, {name: x})[0]
        print(f"  constant ESR at {a.against} / now: {med[f'at {a.against}'] / med['constant ESR']:.2f}x the time "
              f"(max |difference| {float(np.abs(yb - y1).max()):.2e})")
    if a.int8:
        yq = rows[2][1].run(None, {name: x})[0]
        print(f"  int8 / constant ESR: {med['int8'] / med['constant ESR']:.2f}x the time "
              f"(max |difference| {float(np.abs(yq - y1).max()):.2e}); still float there: {float_convs(q)}")
    print(f"  ops after onnxruntime's optimizer: shipped {dict(optimized_ops(shipped))}")
    print(f"                                     constant ESR {dict(optimized_ops(folded))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
