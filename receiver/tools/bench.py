"""``occ-rx bench``: how fast this machine decodes frames, per equalizer and per stage.

Receiver only (numpy, onnxruntime, opencv): no torch, no ``trainer``, so it runs on a Pi.  The
frames are synthesised with :mod:`receiver.tools.simulate` (a few distinct frames, decoded over and
over) or read from a capture directory.  Every equalizer runs through the real
:class:`~receiver.pipeline.FrameDecoder`; per-stage times are the pipeline's own
``timings_ms`` (preprocess, equalize, decode).

The reference row, ``paper``, is the paper's configuration measured in the same run through the
same receiver: the same preprocessing, the two-stage CAE (``cae2``, float) over six 256x16
windows per frame (the paper's six per 1080-row frame), the same sync and decoding.  The rows
take turns of 20 frames through the run (:func:`measure`), and every other row's ``x paper``
column is its median frame time divided by that one, which holds on a busy machine where
absolute times do not.

Peak memory is what :mod:`tracemalloc` sees (Python and numpy allocations) during a few extra
frames decoded with tracing on; onnxruntime's own arena is not in it.  The process's maximum
resident set size (``ru_maxrss``) is printed once at the end.

MACs per frame: the ONNX graph's count per call (:mod:`receiver.tools.macs`) at the batch the
equalizer actually sends (CAE: windows per frame x one 256x16 window; MLP: one column of the
ROI's rows); "-" for the numpy detectors (``none``, ``mlse``).
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
import tracemalloc
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from receiver.equalizers import EQUALIZERS, model_topology
from receiver.equalizers import windows as win
from receiver.phy.link import LinkParams
from receiver.types import Frame, SceneInfo

PAPER_WINDOWS = 6
WINDOW = (256, 16)


@dataclass
class SpeedResult:
    name: str  # equalizer name, or "paper"
    threads: int
    frames: int
    total_ms: list[float] = field(default_factory=list, repr=False)
    stage_ms: dict[str, list[float]] = field(default_factory=dict, repr=False)
    peak_kib: float | None = None
    macs_per_frame: int | None = None
    windows_per_frame: float | None = None
    model: str | None = None
    packets: int = 0
    note: str = ""

    @property
    def median_ms(self) -> float:
        return statistics.median(self.total_ms) if self.total_ms else float("nan")

    @property
    def p95_ms(self) -> float:
        return percentile(self.total_ms, 95)

    @property
    def fps(self) -> float:
        m = self.median_ms
        return 1e3 / m if m > 0 else float("nan")

    def stage_median(self, stage: str) -> float:
        v = self.stage_ms.get(stage)
        return statistics.median(v) if v else float("nan")

    def to_dict(self, paper_ms: float | None = None) -> dict:
        return {
            "equalizer": self.name, "threads": self.threads, "frames": self.frames, "model": self.model or "",
            "median_ms": round(self.median_ms, 3), "p95_ms": round(self.p95_ms, 3), "fps": round(self.fps, 2),
            "preprocess_ms": round(self.stage_median("preprocess"), 3),
            "equalize_ms": round(self.stage_median("equalize"), 3),
            "decode_ms": round(self.stage_median("decode"), 3),
            "peak_kib": None if self.peak_kib is None else round(self.peak_kib, 1),
            "macs_per_frame": self.macs_per_frame,
            "windows_per_frame": None if self.windows_per_frame is None else round(self.windows_per_frame, 2),
            "x_paper": None if not paper_ms else round(self.median_ms / paper_ms, 3),
            "packets": self.packets, "note": self.note,
        }


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if values else float("nan")


# --------------------------------------------------------------------------- frames
def synth_frames(exposure_us: float = 444.0, snr_db: float | None = 20.0, n: int = 12,
                 columns: int | None = None, seed: int = 1) -> tuple[SceneInfo, list[Frame]]:
    """``n`` distinct simulated frames (full 1920x1080 unless ``columns`` crops them)."""
    from receiver.tools.simulate import SimConfig, simulate_frames

    cfg = SimConfig(link=LinkParams(exposure_us=exposure_us), snr_db=snr_db, seed=seed, source_rows=(0.03, 0.97))
    if columns:
        cfg = cfg.keep_columns(columns)
    return cfg.scene(), [f for f, _ in simulate_frames(cfg, n)]


def capture_frames(directory: str | Path, n: int | None = None) -> tuple[SceneInfo, list[Frame]]:
    """The first ``n`` readable frames of a capture directory (bad frames are reported and skipped)."""
    from receiver.io.capture import CaptureError, open_capture

    cap = open_capture(directory)
    frames: list[Frame] = []
    for item in cap:
        if isinstance(item, CaptureError):
            print(f"occ-rx bench: skipping {item}", file=sys.stderr)
            continue
        frames.append(item)
        if n and len(frames) >= n:
            break
    if not frames:
        raise ValueError(f"{directory}: no readable frames")
    return cap.scene, frames


# --------------------------------------------------------------------------- measuring
def _macs_for(model_path: Path | None, topology: str | None, windows: float | None, rows: int | None) -> int | None:
    if model_path is None or topology is None:
        return None
    from receiver.tools.macs import count_macs

    try:
        if topology == "mlp":
            return count_macs(model_path, (1, 1, int(rows or 1))).total
        planes = 2 if topology.startswith("cae-general") else 1  # the general CAE's second plane: log10(ESR)
        per_window = count_macs(model_path, (1, planes, *WINDOW)).total
        return int(round(per_window * (windows or 0)))
    except Exception as e:  # a count is a nicety: never let it stop a benchmark
        print(f"occ-rx bench: cannot count MACs of {model_path}: {e}", file=sys.stderr)
        return None


def bench_preprocess_config():
    """The default preprocessing, but with the ambient pattern's gate held shut: the bench decodes the same
    few frames over and over, and their data, averaged over those repeats, is a pattern that does not move
    (no real scene repeats its frames).  Its measurement and running average still run every frame, so
    their cost is in the figures."""
    from dataclasses import replace

    from receiver.frontend.preprocess import PreprocessConfig

    cfg = PreprocessConfig()
    return replace(cfg, ambient=replace(cfg.ambient, ratio=float("inf"), keep_ratio=float("inf")))


class _Row:
    """One row of the table: a FrameDecoder and what its frames measured."""

    def __init__(self, scene: SceneInfo, equalizer: str, threads: int, n_frames: int, models_dir=None,
                 model=None, decoder_kwargs: dict | None = None, label: str | None = None):
        from receiver.pipeline import FrameDecoder

        self.equalizer, self.model_arg, self.models_dir = equalizer, model, models_dir
        self.count = (decoder_kwargs or {}).get("equalizer_options", {}).get("windows")
        kwargs = dict(decoder_kwargs or {})
        kwargs.setdefault("preprocess_config", bench_preprocess_config())
        self.dec = FrameDecoder(scene, equalizer=equalizer, threads=threads, models_dir=models_dir, model=model,
                                **kwargs)
        self.res = SpeedResult(label or equalizer, threads, n_frames)
        self.windows: list[int] = []
        self.rows: list[int] = []
        self.model_name: str | None = None

    def step(self, frame: Frame) -> None:
        t0 = time.perf_counter()
        r = self.dec.decode(frame)
        self.res.total_ms.append(1e3 * (time.perf_counter() - t0))
        for k, v in r.timings_ms.items():
            self.res.stage_ms.setdefault(k, []).append(v)
        self.res.packets += len(r.packets)
        if r.lit:
            n = r.lit[1] - r.lit[0]
            self.rows.append(n)
            if (model_topology(self.equalizer) or "").startswith("cae-general"):  # windows over resampled rows
                from receiver.frontend.resample import CANONICAL_ROWS_PER_CHIP, canonical_length, ratio_for

                n = canonical_length(n, ratio_for(self.dec.scene.link.rows_per_chip, CANONICAL_ROWS_PER_CHIP))
            self.windows.append(len(win.window_starts(n, WINDOW[0], count=self.count)))
        self.model_name = r.model or self.model_name

    def memory(self, frames: list[Frame], n: int) -> None:
        if n:
            tracemalloc.start()
            for i in range(n):
                self.dec.decode(frames[i % len(frames)])
            self.res.peak_kib = tracemalloc.get_traced_memory()[1] / 1024
            tracemalloc.stop()

    def finish(self) -> SpeedResult:
        res = self.res
        topology = model_topology(self.equalizer)
        res.model = self.model_name
        if topology is not None:
            res.windows_per_frame = float(np.mean(self.windows)) if self.windows and topology != "mlp" else None
            path = None
            if self.model_name:
                path = Path(self.model_arg) if self.model_arg else _model_path(self.model_name, self.models_dir)
            res.macs_per_frame = _macs_for(path, topology, res.windows_per_frame,
                                           int(np.median(self.rows)) if self.rows else None)
        return res


BLOCK = 20  # frames a row decodes in a row before the next row's turn
SETTLE = 10  # untimed frames at the start of each row's turn


def measure(rows: list[_Row], frames: list[Frame], n_frames: int, warmup: int = 3, memory_frames: int = 3,
            block: int = BLOCK, settle: int = SETTLE) -> None:
    """Decode ``n_frames`` frames (cycling ``frames``) with every row, in turns of ``block`` frames.

    Taking turns puts every row under the same machine load over the run, so the
    ratios between rows hold on a busy machine where absolute times do not.  The
    turns are blocks, not single frames: a receiver decodes only its own frames, and
    a row that ran right after another row's frame would start with that row's data
    in the caches (it made the light rows about 1.5x slower than alone).  Each turn
    starts with ``settle`` untimed frames: with one, the row that ran right after the
    paper's turn was still 3-5 % slower than the same work in another place of the
    turn (``auto`` and ``cae+mlse``, which run the same path at 210 us, swapped their
    times with their places; 2026-12-24, docs/speed.md), and ten took that away.
    """
    for row in rows:
        for i in range(warmup):
            row.dec.decode(frames[i % len(frames)])
    done = 0
    while done < n_frames:
        k = min(block, n_frames - done)
        for row in rows:
            for j in range(max(1, settle)):  # warm this row's caches, untimed
                row.dec.decode(frames[(done + k + j) % len(frames)])
            for i in range(done, done + k):
                row.step(frames[i % len(frames)])
        done += k
    for row in rows:
        row.memory(frames, memory_frames)


def paper_row(scene: SceneInfo, threads: int, n_frames: int, models_dir=None) -> _Row:
    """The paper's configuration through the same receiver: the same preprocessing, the two-stage
    CAE (cae2, float) over six 256x16 windows per frame, the same sync and decoding."""
    return _Row(scene, "cae2", threads, n_frames, models_dir, label="paper",
                decoder_kwargs={"equalizer_options": {"windows": PAPER_WINDOWS}})


def _model_path(name: str, models_dir) -> Path | None:
    from receiver.equalizers.models import default_models_dir

    p = (Path(models_dir) if models_dir else default_models_dir()) / name
    return p if p.is_file() else None


def available_equalizers(scene: SceneInfo, models_dir=None) -> tuple[list[str], list[str]]:
    """(equalizers that can run here, notes on those that cannot: missing models)."""
    from receiver.equalizers.models import available_models

    have = {m.topology for m in available_models(models_dir)}
    ok, notes = [], []
    for name, (_, topology) in EQUALIZERS.items():
        if topology is None or topology in have:
            ok.append(name)
        else:
            notes.append(f"{name}: no {topology} model in the models directory")
    return ok, notes


# --------------------------------------------------------------------------- table
def format_table(results: list[SpeedResult], paper_ms: dict[int, float]) -> str:
    head = (f"{'equalizer':<11} {'thr':>3} {'median ms':>9} {'p95 ms':>8} {'fps':>7} {'pre':>6} {'eq':>7} "
            f"{'dec':>6} {'x paper':>7} {'MACs/frame':>12} {'win':>4} {'peak KiB':>9}")
    lines = [head, "-" * len(head)]
    for r in results:
        d = r.to_dict(paper_ms.get(r.threads))
        macs = f"{d['macs_per_frame']:,}" if d["macs_per_frame"] else "-"
        wpf = f"{d['windows_per_frame']:.1f}" if d["windows_per_frame"] else "-"
        xp = f"{d['x_paper']:.2f}" if d["x_paper"] is not None else "-"
        peak = f"{d['peak_kib']:,.0f}" if d["peak_kib"] is not None else "-"
        st = {k: ("-" if not np.isfinite(d[k]) else f"{d[k]:.2f}") for k in ("preprocess_ms", "equalize_ms", "decode_ms")}
        lines.append(f"{r.name:<11} {r.threads:>3} {d['median_ms']:>9.2f} {d['p95_ms']:>8.2f} {d['fps']:>7.1f} "
                     f"{st['preprocess_ms']:>6} {st['equalize_ms']:>7} {st['decode_ms']:>6} {xp:>7} "
                     f"{macs:>12} {wpf:>4} {peak:>9}")
    return "\n".join(lines)


def run_bench(scene: SceneInfo, frames: list[Frame], equalizers: list[str], threads: list[int],
              n_frames: int = 100, models_dir=None, progress=None) -> tuple[list[SpeedResult], dict[int, float]]:
    """The paper row and every equalizer at every thread count, the rows taking turns of 20 frames
    (:func:`measure`); returns (results, paper median per thread count)."""
    from receiver.equalizers.models import ModelError

    results: list[SpeedResult] = []
    paper_ms: dict[int, float] = {}
    for t in threads:
        rows: list[_Row] = []
        try:
            rows.append(paper_row(scene, t, n_frames, models_dir))
        except ModelError as e:
            if progress:
                progress(f"paper reference skipped: {e}")
        for name in equalizers:
            if t != threads[0] and model_topology(name) is None:
                continue  # numpy equalizers ignore the onnxruntime thread count: measured once
            try:
                rows.append(_Row(scene, name, t, n_frames, models_dir))
            except ModelError as e:
                if progress:
                    progress(f"{name} skipped: {e}")
        if progress:
            progress(f"{t} thread(s): {', '.join(r.res.name for r in rows)}, {n_frames} frames each, in turns of "
                     f"{BLOCK}")
        measure(rows, frames, n_frames)
        for row in rows:
            r = row.finish()
            results.append(r)
            if r.name == "paper":
                paper_ms[t] = r.median_ms
            if progress:
                progress(f"{r.name}, {t} thread(s): {r.median_ms:.2f} ms/frame")
    return results, paper_ms


# --------------------------------------------------------------------------- the whole frame path
class _PathRow:
    """One whole-path row: a source's ``read()``, ``FrameDecoder.decode`` and a sink's write, per frame.

    ``source=None`` is the reference: the decode alone, of frames already in memory."""

    def __init__(self, label: str, scene: SceneInfo, source=None, frames: list[Frame] | None = None,
                 threads: int = 1, models_dir=None) -> None:
        from receiver.io.sinks import StdoutSink
        from receiver.pipeline import FrameDecoder

        self.label, self.source, self.frames = label, source, frames
        self.dec = FrameDecoder(scene, equalizer="cae", threads=threads, models_dir=models_dir)
        self.sink = StdoutSink(open(os.devnull, "w"))
        self.total: list[float] = []
        self.read: list[float] = []
        self.decode: list[float] = []
        self.packets = 0
        self.i = 0

    def step(self, timed: bool = True) -> None:
        t0 = time.perf_counter()
        if self.source is not None:
            frame = self.source.read()
        else:
            assert self.frames is not None
            frame = self.frames[self.i % len(self.frames)]
        self.i += 1
        t1 = time.perf_counter()
        r = self.dec.decode(frame)
        t2 = time.perf_counter()
        for pk in r.packets:
            self.sink.publish(pk)
        del frame  # the frame (and a camera buffer it holds) goes back before the next read
        t3 = time.perf_counter()
        if timed:
            self.read.append(1e3 * (t1 - t0))
            self.decode.append(1e3 * (t2 - t1))
            self.total.append(1e3 * (t3 - t0))
            self.packets += len(r.packets)


def video_file(frames: list[Frame], path: Path, fps: float = 30.0) -> Path:
    """Write frames (RGB) as an MJPG AVI with OpenCV, the format a USB camera usually streams."""
    import cv2

    h, w = frames[0].image.shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), fps, (w, h))
    if not vw.isOpened():
        raise RuntimeError(f"OpenCV cannot write {path}")
    for f in frames:
        img = f.image if f.image.ndim == 3 else np.repeat(f.image[..., None], 3, axis=2)
        vw.write(np.ascontiguousarray(img[..., ::-1]))
    vw.release()
    return path


class _LoopingV4l2:
    """The V4L2 backend on a video file, reopened at its end (the file stands in for the device)."""

    def __init__(self, scene: SceneInfo, path: Path) -> None:
        import cv2

        from receiver.io.cameras.v4l2 import V4l2Camera

        self.make = lambda: V4l2Camera(scene, device=str(path), capture_factory=lambda d: cv2.VideoCapture(d))
        self.cam = self.make()
        self.cam.start()

    def read(self):
        from receiver.io.cameras.base import CameraError

        try:
            return self.cam.read()
        except CameraError:
            self.cam.stop()
            self.cam = self.make()
            self.cam.start()
            return self.cam.read()


def standin_camera(scene: SceneInfo, frames: list[Frame], stream: str = "main", raw_format: str = "SRGGB10_CSI2P"):
    """The picamera2 backend on the STAND-IN module, its buffers holding ``frames`` (docs/pi.md)."""
    from receiver.io import raw
    from receiver.io.cameras import picamera2_standin as standin
    from receiver.io.cameras.picamera2_backend import Picamera2Camera

    def feed(cam, name, k):
        img = frames[k % len(frames)].image
        if name == "raw":
            g = img[..., 1] if img.ndim == 3 else img
            lin = g.astype(np.float64) / 255.0  # occ-sim's sRGB frames back to light, as 10 bits
            from receiver.phy.gamma import decode_gamma

            v = (64 + np.rint(decode_gamma(lin, "srgb") * (1023 - 64))).astype(np.uint16)
            fmt = raw.parse_format(cam.camera_config["raw"]["format"])
            mosaic = raw.mosaic({"red": v, "green": v, "blue": v}, fmt)
            return standin.bayer_buffer(mosaic, fmt.name)
        rgb = img if img.ndim == 3 else np.repeat(img[..., None], 3, axis=2)
        w, h = cam.camera_config["main"]["size"]
        if rgb.shape[:2] != (h, w):  # the raw configuration's small main stream (unread)
            rgb = np.zeros((h, w, 3), np.uint8)
        return standin.rgb_buffer(rgb, cam.camera_config["main"]["format"])

    standin.feed = feed
    standin.distinct_frames = len(frames)
    cam = Picamera2Camera(replace(scene, channel="green"), module=standin, stream=stream,
                          raw_format=raw_format if stream == "raw" else None)
    cam.start()
    return cam


def run_frame_path(scene: SceneInfo, frames: list[Frame], n_frames: int = 200, video: bool = True,
                   models_dir=None, progress=None, block: int = BLOCK) -> list[dict]:
    """Whole-path rows, taking turns of ``block`` frames: the decode alone (the reference), the picamera2
    stand-in's main stream (XBGR8888) and raw stream (SRGGB10_CSI2P), and the V4L2 backend on an MJPG
    file.  Each row: median ms per frame (read + decode + sink) and its ratio to the decode alone."""
    import tempfile

    rows = [_PathRow("decode alone", scene, frames=frames, models_dir=models_dir)]
    cam = standin_camera(scene, frames)
    rows.append(_PathRow("picamera2 stand-in, main XBGR8888", cam.scene, source=cam, models_dir=models_dir))
    raw_cam = standin_camera(scene, frames, stream="raw")
    rows.append(_PathRow("picamera2 stand-in, raw SRGGB10_CSI2P", raw_cam.scene, source=raw_cam,
                         models_dir=models_dir))
    tmp = tempfile.TemporaryDirectory()
    if video:
        path = video_file(frames, Path(tmp.name) / "frames.avi", scene.fps)
        rows.append(_PathRow("v4l2 backend, MJPG video file", scene, source=_LoopingV4l2(scene, path),
                             models_dir=models_dir))
    for r in rows:
        for _ in range(3):
            r.step(timed=False)
    done = 0
    while done < n_frames:
        k = min(block, n_frames - done)
        for r in rows:
            r.step(timed=False)
            for _ in range(k):
                r.step()
        done += k
    from receiver.io.cameras import picamera2_standin

    picamera2_standin.feed = None  # the stand-in's module state back as it was (the cameras hold their pools)
    ref = statistics.median(rows[0].total)
    out = []
    for r in rows:
        d = {"path": r.label, "frames": len(r.total), "median_ms": round(statistics.median(r.total), 3),
             "p95_ms": round(percentile(r.total, 95), 3), "read_ms": round(statistics.median(r.read), 3),
             "decode_ms": round(statistics.median(r.decode), 3),
             "x_decode": round(statistics.median(r.total) / ref, 2), "packets": r.packets}
        out.append(d)
        if progress:
            progress(f"{r.label}: {d['median_ms']:.2f} ms/frame ({d['x_decode']:.2f}x the decode alone)")
    cam.stop()
    raw_cam.stop()
    tmp.cleanup()
    return out


def format_path_table(rows: list[dict]) -> str:
    head = f"{'frame path':<40} {'median ms':>9} {'p95 ms':>8} {'read':>6} {'decode':>7} {'x decode':>8} {'packets':>7}"
    lines = [head, "-" * len(head)]
    for d in rows:
        lines.append(f"{d['path']:<40} {d['median_ms']:>9.2f} {d['p95_ms']:>8.2f} {d['read_ms']:>6.2f} "
                     f"{d['decode_ms']:>7.2f} {d['x_decode']:>8.2f} {d['packets']:>7}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="occ-rx bench",
        description="Measure per-frame decode time on this machine for each equalizer (median and 95th "
                    "percentile, per stage), frames per second, MACs per frame and peak memory, with a "
                    "ratio against the paper's configuration (two-stage CAE over six 256x16 windows per "
                    "frame) measured in the same run. Needs only the receiver (no torch).",
        epilog="examples:\n  occ-rx bench                      simulated 1920x1080 frames, every equalizer\n"
               "  occ-rx bench --capture captured/  frames of a capture directory\n"
               "  occ-rx bench -e cae2 mlse -n 200 --threads 1 4",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--capture", metavar="DIR", help="use the frames of this capture directory instead of simulating")
    p.add_argument("-n", "--frames", type=int, default=100, help="timed frames per equalizer (default 100)")
    p.add_argument("--distinct", type=int, default=12,
                   help="distinct simulated frames, decoded in turn (default 12)")
    p.add_argument("-e", "--equalizers", nargs="+", default=None,
                   help=f"equalizers to time (default: every one with a model; choices {', '.join(EQUALIZERS)})")
    p.add_argument("--threads", type=int, nargs="+", default=None,
                   help=f"onnxruntime thread counts (default: 1 and all {os.cpu_count()})")
    p.add_argument("--exposure-us", type=float, default=444.0, help="simulated exposure (default 444)")
    p.add_argument("--snr-db", type=float, default=20.0, help="simulated camera-domain SNR (default 20)")
    p.add_argument("--keep-columns", type=int, default=None, metavar="N",
                   help="simulate only N columns around the source (default: full 1920-column frames)")
    p.add_argument("--models-dir", default=None, help="models directory (default: the shipped models/)")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--frame-path", action="store_true",
                   help="time the whole frame path instead (source read + decode + sink write per frame): the "
                        "picamera2 stand-in's main and raw streams and the V4L2 backend on an MJPG video file, "
                        "against the decode alone (docs/pi.md)")
    a = p.parse_args(argv)
    if a.frames < 1 or a.distinct < 1:
        p.error("--frames and --distinct must be at least 1")

    def say(msg: str) -> None:
        print(f"occ-rx bench: {msg}", file=sys.stderr, flush=True)

    try:
        if a.capture:
            scene, frames = capture_frames(a.capture, max(a.distinct, 1) * 10)
            src = f"capture {a.capture} ({len(frames)} frames, {scene.width}x{scene.height})"
        else:
            scene, frames = synth_frames(a.exposure_us, a.snr_db, a.distinct, a.keep_columns)
            src = (f"{len(frames)} simulated {scene.width}x{scene.height} frames, exposure {a.exposure_us:g} us, "
                   f"SNR {a.snr_db:g} dB")
    except Exception as e:
        say(str(e))
        return 2
    if a.frame_path:
        say(f"{src}; whole frame path, {a.frames} timed frames per row, in turns of {BLOCK}")
        rows = run_frame_path(scene, frames, a.frames, models_dir=a.models_dir, progress=say)
        print(f"occ-rx bench --frame-path on {platform_line()}")
        print(f"frames: {src}")
        print(format_path_table(rows))
        print("times: wall clock per frame: the source's read(), FrameDecoder.decode (default equalizer, one "
              "thread), the packets' JSON lines written to a sink; 'x decode' = median / the decode alone's")
        if a.json:
            import json

            Path(a.json).write_text(json.dumps({"machine": platform_line(), "frames": src, "frame_path": rows},
                                               indent=1))
        return 0
    ok, notes = available_equalizers(scene, a.models_dir)
    eqs = a.equalizers or ok
    bad = [e for e in eqs if e not in EQUALIZERS]
    if bad:
        p.error(f"unknown equalizer(s) {', '.join(bad)}; choose from {', '.join(EQUALIZERS)}")
    for n in notes:
        say(n)
    threads = a.threads or sorted({1, os.cpu_count() or 1})
    say(f"{src}; {a.frames} timed frames per row")
    results, paper_ms = run_bench(scene, frames, eqs, threads, a.frames, a.models_dir, progress=say)
    print(f"occ-rx bench on {platform_line()}")
    print(f"frames: {src}")
    print(format_table(results, paper_ms))
    print("times: wall clock per frame through FrameDecoder (preprocess + equalize + decode); 'x paper' = median "
          "/ the paper row's median at the same thread count; peak KiB: tracemalloc (Python/numpy only)")
    print(f"max RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    if a.json:
        import json

        Path(a.json).write_text(json.dumps({"machine": platform_line(), "frames": src,
                                            "results": [r.to_dict(paper_ms.get(r.threads)) for r in results]},
                                           indent=1))
    return 0


def platform_line() -> str:
    import platform

    try:
        import onnxruntime as ort

        ortv = ort.__version__
    except ImportError:  # pragma: no cover
        ortv = "?"
    load = ""
    if hasattr(os, "getloadavg"):
        load = f", load average {os.getloadavg()[0]:.1f}"
    return (f"{platform.machine()} {platform.system()} {platform.release()}, {os.cpu_count()} logical CPUs, "
            f"python {platform.python_version()}, numpy {np.__version__}, onnxruntime {ortv}{load}")


if __name__ == "__main__":
    sys.exit(main())
