"""Multiply-accumulates of an ONNX model, counted from its graph (``python -m receiver.tools.macs MODEL``).

Counted nodes and their MACs (batch included, bias additions and activations not counted):

- ``Conv``: output elements x (input channels / group) x kernel area;
- ``ConvTranspose``: input elements x (output channels / group) x kernel area;
- ``Gemm`` and ``MatMul``: output elements x the shared (inner) dimension.

The layer sizes come from the graph's own tensors at a given input shape, found in one of two
ways, so the count works wherever the receiver does:

- ``"onnx"`` (used when the ``onnx`` package is installed, i.e. with the trainer): the model is
  loaded with ``onnx``, every counted node's inputs and outputs are made graph outputs, and one
  onnxruntime run at the input shape gives their exact shapes;
- ``"profile"`` (receiver only, e.g. on a Pi without ``onnx``): one onnxruntime run with
  profiling on, graph optimisations off so that nodes map one to one to the graph's, and the
  shapes each node recorded in the profile.

Both read the real shapes, so "same" padding, pooling and upsampling need no reimplementation
here; ``tests/receiver/test_bench.py`` checks both against a hand count of the two-stage CAE (docs/spec.md
section 4): 46,776,320 MACs per 256x16 window.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

COUNTED = ("Conv", "ConvTranspose", "Gemm", "MatMul")


@dataclass
class LayerMacs:
    name: str
    op: str
    input_shape: tuple[int, ...]
    weight_shape: tuple[int, ...]
    output_shape: tuple[int, ...]
    macs: int


@dataclass
class MacCount:
    path: Path
    input_shape: tuple[int, ...]
    method: str  # "onnx" or "profile"
    layers: list[LayerMacs] = field(default_factory=list)

    @property
    def total(self) -> int:
        return sum(layer.macs for layer in self.layers)

    def table(self) -> str:
        lines = [f"{'op':<14} {'input':<20} {'weight':<18} {'output':<20} {'MACs':>14}"]
        for la in self.layers:
            lines.append(f"{la.op:<14} {str(la.input_shape):<20} {str(la.weight_shape):<18} "
                         f"{str(la.output_shape):<20} {la.macs:>14,}")
        lines.append(f"{'total':<74} {self.total:>14,}")
        return "\n".join(lines)


def layer_macs(op: str, attrs: dict, x: tuple, w: tuple, y: tuple, trans_a: int = 0, trans_b: int = 0) -> int:
    """MACs of one node from its input, weight (second input) and output shapes."""
    if op == "Conv":
        # w = (C_out, C_in / group, k...): a grouped conv is counted right without the group attribute
        return math.prod(y) * int(w[1]) * math.prod(w[2:])
    if op == "ConvTranspose":
        # w = (C_in, C_out / group, k...)
        return math.prod(x) * int(w[1]) * math.prod(w[2:])
    if op == "Gemm":
        k = x[0] if trans_a else x[-1]
        return math.prod(y) * int(k)
    if op == "MatMul":
        return math.prod(y) * int(x[-1])
    raise ValueError(f"not a counted op: {op}")


def _input_name_and_dummy(sess, input_shape):
    inp = sess.get_inputs()[0]
    return inp.name, np.zeros(input_shape, dtype=np.float32)


def _count_with_onnx(path: Path, input_shape: tuple) -> list[LayerMacs]:
    import onnx
    import onnxruntime as ort

    model = onnx.load(str(path))
    g = model.graph
    inits = {t.name: tuple(int(d) for d in t.dims) for t in g.initializer}
    nodes = [n for n in g.node if n.op_type in COUNTED]
    have = {o.name for o in g.output}
    wanted: list[str] = []
    for n in nodes:
        for name in list(n.input[:2]) + [n.output[0]]:
            if name and name not in inits and name not in have and name not in wanted:
                wanted.append(name)
    for name in wanted:
        g.output.append(onnx.helper.make_empty_tensor_value_info(name))
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    opts.log_severity_level = 3
    sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    in_name, dummy = _input_name_and_dummy(sess, input_shape)
    names = [o.name for o in sess.get_outputs()]
    outs = dict(zip(names, sess.run(names, {in_name: dummy})))
    outs[in_name] = dummy

    def shape(name):
        return inits[name] if name in inits else tuple(int(d) for d in outs[name].shape)

    layers = []
    for n in nodes:
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
        x, w, y = shape(n.input[0]), shape(n.input[1]), shape(n.output[0])
        macs = layer_macs(n.op_type, attrs, x, w, y, int(attrs.get("transA", 0)), int(attrs.get("transB", 0)))
        layers.append(LayerMacs(n.name or n.output[0], n.op_type, x, w, y, macs))
    return layers


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        b = buf[i]
        i += 1
        v |= (b & 0x7F) << shift
        shift += 7
        if b < 0x80:
            return v, i


def _fields(buf: bytes):
    """(field number, wire type, value) of one protobuf message; value: int or bytes."""
    i, n = 0, len(buf)
    while i < n:
        key, i = _varint(buf, i)
        f, wt = key >> 3, key & 7
        v: int | bytes
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 2:
            ln, i = _varint(buf, i)
            v, i = buf[i:i + ln], i + ln
        elif wt == 1:
            v, i = buf[i:i + 8], i + 8
        elif wt == 5:
            v, i = buf[i:i + 4], i + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wt}")
        yield f, wt, v


def graph_weights(path: Path) -> tuple[list[list[str]], dict[str, tuple[int, ...]]]:
    """Without ``onnx``: each node's input names (graph order) and the initializers' shapes.

    A minimal protobuf reader of ModelProto.graph (7) -> GraphProto.node (1: NodeProto.input 1)
    and .initializer (5: TensorProto.dims 1, .name 8); nothing else of the file is interpreted.
    """
    data = Path(path).read_bytes()
    graph = next((v for f, wt, v in _fields(data) if f == 7 and wt == 2), None)
    if graph is None:
        raise ValueError(f"{path}: no graph in the ONNX file")
    nodes: list[list[str]] = []
    inits: dict[str, tuple[int, ...]] = {}
    for f, wt, v in _fields(graph):
        if f == 1 and wt == 2:
            nodes.append([x.decode() for nf, nwt, x in _fields(v) if nf == 1 and nwt == 2])
        elif f == 5 and wt == 2:
            dims: list[int] = []
            name = ""
            for tf, twt, x in _fields(v):
                if tf == 1 and twt == 0:
                    dims.append(x)
                elif tf == 1 and twt == 2:  # packed
                    j = 0
                    while j < len(x):
                        d, j = _varint(x, j)
                        dims.append(d)
                elif tf == 8 and twt == 2:
                    name = x.decode()
            inits[name] = tuple(dims)
    return nodes, inits


def _count_with_profile(path: Path, input_shape: tuple) -> list[LayerMacs]:
    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="occ-macs-") as tmp:
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        opts.enable_profiling = True
        opts.profile_file_prefix = os.path.join(tmp, "profile")
        opts.log_severity_level = 3
        sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        in_name, dummy = _input_name_and_dummy(sess, input_shape)
        sess.run(None, {in_name: dummy})
        events = json.loads(Path(sess.end_profiling()).read_text())
    layers = []
    weights = None
    for e in events:
        args = e.get("args", {})
        op = args.get("op_name")
        if e.get("cat") != "Node" or op not in COUNTED or not e.get("name", "").endswith("_kernel_time"):
            continue
        ins = [tuple(next(iter(t.values()))) for t in args.get("input_type_shape", [])]
        outs = [tuple(next(iter(t.values()))) for t in args.get("output_type_shape", [])]
        if len(ins) < 2 and outs:
            # onnxruntime pre-packs some constant weights (ConvTranspose) and leaves them out of the
            # profile: take the weight's shape from the file itself
            if weights is None:
                weights = graph_weights(path)
            nodes, inits = weights
            idx = int(args.get("node_index", -1))
            names = nodes[idx] if 0 <= idx < len(nodes) else []
            if len(names) > 1 and names[1] in inits:
                ins = [ins[0] if ins else (), inits[names[1]]]
        if len(ins) < 2 or not outs:
            raise ValueError(f"{path}: the profile of node {e['name']} lacks its shapes")
        # the profile does not carry attributes: Gemm's transA is taken as 0 (as exporters write it);
        # a grouped Conv is still right, since the weight's second dimension is C_in / group
        macs = layer_macs(op, {}, ins[0], ins[1], outs[0])
        layers.append(LayerMacs(e["name"][: -len("_kernel_time")], op, ins[0], ins[1], outs[0], macs))
    return layers


def count_macs(path: str | os.PathLike, input_shape: tuple[int, ...] = (1, 1, 256, 16),
               method: str = "auto") -> MacCount:
    """MACs of one run of the model at ``input_shape`` (``method``: "auto", "onnx" or "profile")."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such model file")
    shape = tuple(int(s) for s in input_shape)
    if method == "auto":
        try:
            import onnx  # noqa: F401

            method = "onnx"
        except ImportError:
            method = "profile"
    if method == "onnx":
        layers = _count_with_onnx(path, shape)
    elif method == "profile":
        layers = _count_with_profile(path, shape)
    else:
        raise ValueError(f"method must be 'auto', 'onnx' or 'profile', got {method!r}")
    return MacCount(path, shape, method, layers)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m receiver.tools.macs",
                                description="Count the multiply-accumulates of an ONNX model from its graph.")
    p.add_argument("model", help="ONNX file")
    p.add_argument("--shape", type=int, nargs="+", default=[1, 1, 256, 16],
                   help="input shape (default 1 1 256 16, one CAE window; the MLP takes N 1 L)")
    p.add_argument("--method", choices=("auto", "onnx", "profile"), default="auto")
    a = p.parse_args(argv)
    try:
        c = count_macs(a.model, tuple(a.shape), a.method)
    except (OSError, ValueError) as e:
        print(f"receiver.tools.macs: {e}", file=sys.stderr)
        return 2
    print(f"{c.path.name} at input {c.input_shape} (shapes via {c.method}):")
    print(c.table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
