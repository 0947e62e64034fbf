"""Outputs of every shipped ONNX model on fixed inputs, to compare machines (``make aarch64-check``).

    python -m receiver.tools.onnx_outputs save OUT.npz [--models DIR]
    python -m receiver.tools.onnx_outputs compare A.npz B.npz

``save`` runs each model once (one thread, onnxruntime's default CPU provider) on 8 seeded
windows of its input shape (z-scored normal noise plus a Manchester-like square wave, as the
equalizers feed them) and stores the outputs; ``compare`` prints, per model, the largest
absolute difference and how many outputs differ at all, and exits 1 when a model differs by more
than ``--tol`` (default 1e-4, on outputs of order 1: float32 rounding gives about 1e-6) or is on
one side only.
"""

from __future__ import annotations

import argparse
import platform
import sys
from pathlib import Path

import numpy as np


def _inputs(shape, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dims = [8 if not isinstance(d, int) or d <= 0 else d for d in shape]
    x = rng.standard_normal(dims).astype(np.float32)
    rows = np.arange(dims[2]) if len(dims) >= 3 else np.arange(dims[-1])
    wave = np.where((rows // 5) % 2 == 0, 1.0, -1.0).astype(np.float32)
    if len(dims) == 4:
        x += wave[None, None, :, None]
    return x


def save(out: Path, models_dir: Path) -> int:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    result: dict[str, np.ndarray] = {}
    for i, path in enumerate(sorted(models_dir.glob("*.onnx"))):
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        inp = sess.get_inputs()[0]
        x = _inputs(inp.shape, seed=i)
        y = sess.run(None, {inp.name: x})[0]
        result[path.stem] = np.asarray(y, dtype=np.float32)
    result["__machine__"] = np.array(f"{platform.machine()} onnxruntime {ort.__version__}")
    np.savez(out, **result)  # type: ignore[arg-type]
    print(f"{len(result) - 1} models, {platform.machine()}, onnxruntime {ort.__version__} -> {out}")
    return 0


def compare(a: Path, b: Path, tol: float = 1e-4) -> int:
    A, B = np.load(a), np.load(b)
    print(f"A: {A['__machine__']}   B: {B['__machine__']}")
    names = sorted(set(A.files) & set(B.files) - {"__machine__"})
    worst, over = 0.0, []
    for n in names:
        if A[n].shape != B[n].shape:
            print(f"  {n:28s} shapes differ: {A[n].shape} against {B[n].shape}")
            over.append(n)
            continue
        d = np.abs(A[n].astype(np.float64) - B[n].astype(np.float64))
        d[np.isnan(d)] = np.inf  # a NaN on one side is a difference, not a match
        m = float(d.max())
        worst = max(worst, m)
        if m > tol:
            over.append(n)
        print(f"  {n:28s} max |A-B| {m:.3g}   outputs that differ: {np.count_nonzero(d)} of {d.size}")
    missing = sorted(set(A.files) ^ set(B.files))
    if missing:
        print(f"  only on one side: {', '.join(missing)}")
    print(f"{len(names)} models compared; largest difference {worst:.3g}")
    if over or missing:
        print(f"differ by more than {tol:g}: {', '.join(over + missing)}", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m receiver.tools.onnx_outputs", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("save")
    s.add_argument("out", type=Path)
    s.add_argument("--models", type=Path, default=Path(__file__).resolve().parents[2] / "models")
    c = sub.add_parser("compare")
    c.add_argument("a", type=Path)
    c.add_argument("b", type=Path)
    c.add_argument("--tol", type=float, default=1e-4, help="largest absolute difference allowed (default 1e-4)")
    a = p.parse_args(argv)
    return save(a.out, a.models) if a.cmd == "save" else compare(a.a, a.b, a.tol)


if __name__ == "__main__":
    sys.exit(main())
