"""Per-frame cost and BER of receiver variants, as ratios against the paper's configuration in the same run.

    .venv/bin/python benchmarks/speed.py [--frames 200] [--ber-frames 400] [--exposure 444 161 633]

The paper's configuration: the two-stage CAE (cae2) over six 256x16 windows per
1080-row frame.  Every variant runs the receiver's own stages (Preprocessor ->
equalizer -> PacketDecoder, as receiver.pipeline wires them) over the same
simulated frames, round-robin frame by frame, so all see the same machine load.
Times are process CPU time (time.process_time: the steadier figure on a shared
machine), per stage, medians and 95th percentiles over the frames; wall time is
printed beside.  MACs per frame are counted from each ONNX graph (Conv and
MatMul nodes, shape inference at batch 1) times the windows per frame.

Timing scene: occ-sim defaults (lit rows 1/8..7/8 of the height, 64 columns kept,
sRGB 8-bit, 20 dB).  BER scene: lit rows 0.03..0.97 (more packets per frame).
This is a stand-in until ``occ-rx bench`` (receiver/bench.py) lands.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from receiver import models
from receiver.decoder import PacketDecoder
from receiver.equalizers import make_equalizer
from receiver.equalizers import windows as win
from receiver.equalizers.base import Equalized, RoiSignal
from receiver.link import LinkParams
from receiver.preprocess import Preprocessor
from receiver.simulate import SimConfig, simulate_frames
from receiver.scoring import Score, score_packets

REPO = Path(__file__).resolve().parent.parent
MODELS = REPO / "models"


def onnx_macs(path: str | Path) -> int:
    """Multiply-accumulates of one (1, 1, 256, 16) window through the graph's Conv / MatMul / Gemm nodes."""
    import onnx
    from onnx import shape_inference

    import tempfile

    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:  # fold the exported Pad arithmetic into constants first
        opts = ort.SessionOptions()
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
        opts.optimized_model_filepath = str(Path(tmp) / "folded.onnx")
        opts.log_severity_level = 3
        ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        m = onnx.load(opts.optimized_model_filepath)
    g = m.graph
    inp = g.input[0]
    dims = inp.type.tensor_type.shape.dim
    dims[0].ClearField("dim_param")
    dims[0].dim_value = 1
    m = shape_inference.infer_shapes(m)
    shapes = {}
    for vi in list(m.graph.value_info) + list(m.graph.input) + list(m.graph.output):
        shapes[vi.name] = [d.dim_value for d in vi.type.tensor_type.shape.dim]
    inits = {i.name: list(i.dims) for i in m.graph.initializer}
    # a QDQ graph feeds Conv weights through DequantizeLinear: follow it back to the initializer
    producer = {o: n for n in m.graph.node for o in n.output}

    def wshape(name):
        if name in inits:
            return inits[name]
        n = producer.get(name)
        if n is not None and n.op_type == "DequantizeLinear":
            return wshape(n.input[0])
        return shapes.get(name)

    total = 0
    for n in m.graph.node:
        if n.op_type in ("Conv", "ConvInteger", "QLinearConv"):
            w = wshape(n.input[3] if n.op_type == "QLinearConv" else n.input[1])
            out = shapes.get(n.output[0])
            if w and out:
                total += int(np.prod(out[1:])) * int(np.prod(w[1:]))
        elif n.op_type in ("MatMul", "Gemm"):
            w = wshape(n.input[1])
            out = shapes.get(n.output[0])
            if w and out:
                total += int(np.prod(out)) * int(w[0])
    return total


def session_model(path: Path, threads: int = 1, level: str = "all", spin: bool = True) -> models.OnnxModel:
    """An OnnxModel as receiver.models.load_onnx builds it, with a chosen graph optimisation level."""
    import onnxruntime as ort

    base = models.load_onnx(path, threads=threads)
    if level == "all" and spin:
        return base
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = {"none": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                                     "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                                     "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                                     "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[level]
    if not spin:  # worker threads sleep instead of spinning between runs (spinning counts as CPU time)
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    return models.OnnxModel(base.info, sess)


class PaperEqualizer:
    """The paper's configuration: the CAE over six 256x16 windows spread over the frame, lit or not.

    The ROI given holds the lit rows only; six windows are spread over it (they
    overlap more than over 1,080 rows), which costs the same six window
    evaluations and gives a decodable output, so the BER can be scored too.
    """

    name = "paper6"

    def __init__(self, model, n_windows: int = 6):
        self.model = model
        self.n = n_windows

    def equalize(self, roi: RoiSignal) -> Equalized:
        n = roi.rows
        starts = np.round(np.linspace(0, max(n - 256, 0), self.n)).astype(int)
        weights = win.window_weights(starts, n, 256)
        z, ok = win.zscore_windows(win.split(roi.pixels, starts, 256))
        y = self.model.run(z[:, None])
        values = win.merge(y[:, 0].mean(axis=2), starts, n, weights)
        return Equalized(values.astype(np.float32), roi.valid.copy())


@dataclass
class Variant:
    name: str
    equalizer: object
    macs_window: int
    note: str = ""
    t: dict = field(default_factory=lambda: {"preprocess": [], "equalize": [], "decode": [], "total": [],
                                             "wall": []})
    windows: list = field(default_factory=list)
    score: Score = field(default_factory=Score)


def build_variants(exposure: float, names: list[str], threads_all: int) -> list[Variant]:
    out = []
    link = LinkParams(exposure_us=exposure)

    def model_path(topology):
        try:
            info, _ = models.choose_model(link, topology=topology)
        except models.ModelError:  # not shipped (e.g. cae2-int8): benchmark-local models
            info, _ = models.choose_model(link, topology=topology, models_dir=REPO / "build" / "speed" / "models")
        return Path(info.path)

    for name in names:
        topo, _, opt = name.partition(":")  # e.g. "cae1d", "cae1d:t2", "cae1d:basic", "paper6"
        threads = threads_all if opt.startswith("t2") else 1
        spin = opt != "t2nospin"
        level = opt if opt in ("none", "basic", "extended") else "all"
        try:
            if topo == "paper6":
                p = model_path("cae2")
                m = session_model(p, 1)
                out.append(Variant(name, PaperEqualizer(m), onnx_macs(p), f"{p.name}, 6 windows"))
                continue
            p = model_path(topo)
        except models.ModelError as e:
            print(f"  skipping {name}: {e}")
            continue
        m = session_model(p, threads, level, spin)
        out.append(Variant(name, make_equalizer("cae", model=m), onnx_macs(p),
                           f"{p.name}, {threads} thread(s){'' if spin else ' no spinning'}, graph opt {level}"))
    return out


def run_scene(cfg: SimConfig, n_frames: int, variants: list[Variant], timing: bool) -> None:
    scene = cfg.scene()
    pres = {v.name: Preprocessor(scene) for v in variants}
    decs = {v.name: PacketDecoder(scene.link, scene.framing) for v in variants}
    for frame, truth in simulate_frames(cfg, n_frames):
        for v in variants:
            w0, c0 = time.perf_counter(), time.process_time()
            pre = pres[v.name].process(frame, scene.link)
            c1 = time.process_time()
            if pre.roi is None:
                packets = []
                c2 = c3 = c1
            else:
                eq = v.equalizer.equalize(pre.roi)
                c2 = time.process_time()
                res = decs[v.name].decode(eq, pre.roi.row0, frame.index, frame.timestamp_ns, lit=pre.roi.lit)
                c3 = time.process_time()
                packets = res.packets
                if timing:
                    v.windows.append(v.equalizer.n if isinstance(v.equalizer, PaperEqualizer)
                                     else len(win.window_starts(pre.roi.rows)))
            w1 = time.perf_counter()
            if timing:
                for k, dt in (("preprocess", c1 - c0), ("equalize", c2 - c1), ("decode", c3 - c2),
                              ("total", c3 - c0), ("wall", w1 - w0)):
                    v.t[k].append(1e3 * dt)
            else:
                dicts = [{"frame": p.frame, "row": p.row, "row_exact": p.row_exact, "data_bits": p.data_bits}
                         for p in packets]
                v.score = v.score + score_packets(truth, dicts)


def med(xs):
    return float(np.median(xs)) if xs else float("nan")


def p95(xs):
    return float(np.percentile(xs, 95)) if xs else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=200, help="timing frames per exposure")
    ap.add_argument("--ber-frames", type=int, default=400, help="BER frames per exposure (0: skip)")
    ap.add_argument("--exposure", type=float, nargs="+", default=[444.0])
    ap.add_argument("--snr", type=float, default=20.0)
    ap.add_argument("--variants", nargs="+",
                    default=["paper6", "cae2", "cae2:t2", "cae1d", "cae1d:t2", "cae1d:t2nospin", "cae1d:basic", "cae1d:none",
                             "cae1d-int8", "cae2-int8"])
    a = ap.parse_args(argv)
    print(f"# machine: {platform.machine()}, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}; "
          f"times: process CPU ms (median / p95), wall median beside")
    for exp in a.exposure:
        variants = build_variants(exp, a.variants, os.cpu_count() or 1)
        link = LinkParams(exposure_us=exp)
        tcfg = SimConfig(link=link, snr_db=a.snr, seed=11).keep_columns(64)
        run_scene(tcfg, a.frames, variants, timing=True)
        if a.ber_frames:
            bcfg = SimConfig(link=link, snr_db=a.snr, seed=3, source_rows=(0.03, 0.97)).keep_columns(64)
            run_scene(bcfg, a.ber_frames, variants, timing=False)
        paper = next((v for v in variants if v.name == "paper6"), None)
        print(f"\n## {exp:g} us, {a.snr:g} dB, sRGB 8-bit, 64 columns; timing {a.frames} frames (lit rows "
              f"1/8..7/8), BER {a.ber_frames} frames (lit rows 0.03..0.97); load {os.getloadavg()[0]:.2f}")
        print("| variant | windows/frame | MACs/frame | preprocess | equalize | decode | total (p95) | wall | "
              "x cheaper than paper (total CPU) | x (equalize) | BER |")
        print("|---|---|---|---|---|---|---|---|---|---|---|")
        for v in variants:
            wpf = float(np.mean(v.windows)) if v.windows else float("nan")
            macs = v.macs_window * wpf
            ratio = med(paper.t["total"]) / med(v.t["total"]) if paper else float("nan")
            ratio_eq = med(paper.t["equalize"]) / med(v.t["equalize"]) if paper else float("nan")
            print(f"| {v.name} ({v.note}) | {wpf:.2f} | {macs / 1e6:.1f} M | {med(v.t['preprocess']):.2f} | "
                  f"{med(v.t['equalize']):.2f} | {med(v.t['decode']):.2f} | {med(v.t['total']):.2f} "
                  f"({p95(v.t['total']):.2f}) | {med(v.t['wall']):.2f} | {ratio:.2f} | {ratio_eq:.1f} | "
                  f"{v.score.describe() if v.score.bits else '-'} (missed {v.score.missed}) |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
