"""A scene-general CAE with its ESR made a constant, so that onnxruntime folds the FiLM away.

A general model (``models/cae-general*.onnx``) takes two planes: the z-scored window and a constant
plane holding ``log10(ESR)``.  Its graph reduces that plane to one number (one ``ReduceMean``), feeds
it to a small perceptron and scales and shifts every hidden convolution's output by what comes out
(FiLM).  On a link, the ESR is one number for many frames.  With the ``ReduceMean``'s output replaced
by an initializer holding that number, onnxruntime's own optimizer evaluates the perceptron once at
session creation and fuses the scale and shift into the convolutions (its Conv-Mul and Conv-Add
fusions): the network then costs what an unconditioned one does (``benchmarks/film_fold.py``).

The edit is made here on the model's bytes, with the ``protobuf`` runtime that onnxruntime itself
depends on and a five-message subset of ``onnx.proto``'s schema (fields this module does not name
are carried through untouched), so the receiver needs no ``onnx`` package.  ``fold_constant_esr``
returns the edited bytes, or raises :class:`FoldError` saying why the graph is not one it can edit;
the caller checks the folded session against the shipped one before using it
(``receiver.equalizers.models.OnnxModel``).
"""

from __future__ import annotations

import struct

_FLOAT = 1  # onnx.TensorProto.FLOAT


class FoldError(ValueError):
    """The graph does not have the one conditioning ``ReduceMean`` that the fold replaces."""


_CLASSES: dict[str, type] | None = None


def _classes() -> dict[str, type]:
    """Message classes for the subset of onnx.proto that the fold touches, in a private pool."""
    global _CLASSES
    if _CLASSES is not None:
        return _CLASSES
    from google.protobuf import descriptor_pb2, descriptor_pool

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="occ_rx_onnx_subset.proto", package="occ_rx_onnx_subset",
                                             syntax="proto2")

    def message(name: str, fields: list[tuple[str, int, int, int, str]]) -> None:
        m = fdp.message_type.add(name=name)
        for fname, number, ftype, label, type_name in fields:
            f = m.field.add(name=fname, number=number, type=ftype, label=label)
            if type_name:
                f.type_name = f".occ_rx_onnx_subset.{type_name}"

    rep, opt = F.LABEL_REPEATED, F.LABEL_OPTIONAL
    # field numbers as in onnx/onnx.proto (ONNX IR version 3 onwards; unchanged since)
    message("TensorProto", [("dims", 1, F.TYPE_INT64, rep, ""), ("data_type", 2, F.TYPE_INT32, opt, ""),
                            ("name", 8, F.TYPE_STRING, opt, ""), ("raw_data", 9, F.TYPE_BYTES, opt, "")])
    message("NodeProto", [("input", 1, F.TYPE_STRING, rep, ""), ("output", 2, F.TYPE_STRING, rep, ""),
                          ("name", 3, F.TYPE_STRING, opt, ""), ("op_type", 4, F.TYPE_STRING, opt, "")])
    # TypeProto.Tensor and TensorShapeProto.Dimension are nested messages there; the wire format is the same
    message("Dimension", [("dim_value", 1, F.TYPE_INT64, opt, ""), ("dim_param", 2, F.TYPE_STRING, opt, "")])
    message("TensorShapeProto", [("dim", 1, F.TYPE_MESSAGE, rep, "Dimension")])
    message("TypeTensor", [("elem_type", 1, F.TYPE_INT32, opt, ""), ("shape", 2, F.TYPE_MESSAGE, opt, "TensorShapeProto")])
    message("TypeProto", [("tensor_type", 1, F.TYPE_MESSAGE, opt, "TypeTensor")])
    message("ValueInfoProto", [("name", 1, F.TYPE_STRING, opt, ""), ("type", 2, F.TYPE_MESSAGE, opt, "TypeProto")])
    message("GraphProto", [("node", 1, F.TYPE_MESSAGE, rep, "NodeProto"),
                           ("initializer", 5, F.TYPE_MESSAGE, rep, "TensorProto"),
                           ("input", 11, F.TYPE_MESSAGE, rep, "ValueInfoProto"),
                           ("output", 12, F.TYPE_MESSAGE, rep, "ValueInfoProto")])
    message("ModelProto", [("graph", 7, F.TYPE_MESSAGE, opt, "GraphProto")])
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    try:
        from google.protobuf.message_factory import GetMessageClass

        def get(name: str) -> type:
            return GetMessageClass(pool.FindMessageTypeByName(f"occ_rx_onnx_subset.{name}"))
    except ImportError:  # protobuf < 4.21
        from google.protobuf.message_factory import MessageFactory

        factory = MessageFactory(pool)

        def get(name: str) -> type:
            return factory.GetPrototype(pool.FindMessageTypeByName(f"occ_rx_onnx_subset.{name}"))
    _CLASSES = {n: get(n) for n in ("ModelProto", "TensorProto")}
    return _CLASSES


def _drop_dead_nodes(graph) -> None:
    """Remove the nodes none of whose outputs is read (by a node or as a graph output), repeatedly."""
    outputs = {o.name for o in graph.output}
    while True:
        used = {i for n in graph.node for i in n.input} | outputs
        dead = [k for k, n in enumerate(graph.node) if not any(o in used for o in n.output)]
        if not dead:
            return
        for k in reversed(dead):
            del graph.node[k]


def _window_plane_input(graph) -> None:
    """Make the graph's input the window plane alone, (N, 1, 256, 16): the one ``Slice`` that cut it out of
    the two-plane input goes, and what read the slice reads the input.  Run after the ESR plane's readers
    are gone (then that slice is the input's only reader); :class:`FoldError` for any other graph."""
    init = {t.name for t in graph.initializer}
    inputs = [i for i in graph.input if i.name not in init]
    if len(inputs) != 1:
        raise FoldError(f"expected one graph input, found {len(inputs)}")
    inp = inputs[0]
    dims = inp.type.tensor_type.shape.dim
    if len(dims) != 4 or dims[1].dim_value != 2:
        raise FoldError("the input is not (N, 2, H, W)")
    readers = [k for k, n in enumerate(graph.node) if inp.name in n.input]
    if len(readers) != 1 or graph.node[readers[0]].op_type != "Slice":
        raise FoldError(f"expected one Slice to read the input (the window plane), found "
                        f"{[graph.node[k].op_type for k in readers]}")
    out = graph.node[readers[0]].output[0]
    if any(o.name == out for o in graph.output):
        raise FoldError("the window plane's slice is a graph output")
    del graph.node[readers[0]]
    for n in graph.node:
        for i, name in enumerate(n.input):
            if name == out:
                n.input[i] = inp.name
    dims[1].dim_value = 1
    _drop_dead_nodes(graph)  # the slice's constants


def fold_constant_esr(model_bytes: bytes, log10_esr: float, window_plane_only: bool = False) -> bytes:
    """``model_bytes`` with its one ``ReduceMean`` (the conditioning plane's mean) replaced by the
    constant ``log10_esr`` (float32, shape (1, 1), which broadcasts as the per-window mean did).

    The input keeps both planes, the second then read by nothing; with ``window_plane_only`` it is the
    window plane alone, (N, 1, 256, 16), so that a caller need not build the constant plane (nor
    onnxruntime slice it off again).  Raises :class:`FoldError` when the graph has no ``ReduceMean``
    or more than one (not a scene-general CAE as this project exports them), or (``window_plane_only``)
    when its input is not cut by one ``Slice``, and ``ImportError`` when the ``protobuf`` runtime is missing.
    """
    classes = _classes()
    model = classes["ModelProto"]()
    model.ParseFromString(model_bytes)
    nodes = [i for i, n in enumerate(model.graph.node) if n.op_type == "ReduceMean"]
    if len(nodes) != 1:
        raise FoldError(f"expected one ReduceMean (the ESR plane's mean), found {len(nodes)}")
    node = model.graph.node[nodes[0]]
    if len(node.output) != 1:
        raise FoldError(f"the ReduceMean has {len(node.output)} outputs, expected 1")
    out = node.output[0]
    del model.graph.node[nodes[0]]
    _drop_dead_nodes(model.graph)  # the slice that fed it: onnxruntime would still copy the plane
    t = classes["TensorProto"](name=out, data_type=_FLOAT, raw_data=struct.pack("<f", float(log10_esr)))
    t.dims.extend([1, 1])
    model.graph.initializer.append(t)
    if window_plane_only:
        _window_plane_input(model.graph)
    return model.SerializeToString()
