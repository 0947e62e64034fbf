"""``occ-eval``: BER against exposure and SNR, exposure mismatch, every equalizer side by side,
and speed against error, written as a Markdown report with CSV files and PNG plots.

Every scene is simulated by :mod:`receiver.tools.simulate` and decoded by the receiver's own
:class:`~receiver.pipeline.FrameDecoder` (the code ``occ-rx --replay`` runs), frame by frame, in
memory; one scene is also written as a capture directory and decoded by a real
``occ-rx --replay`` process, and the report says whether both give the same packets.  Packets
are scored against the simulator's truth with SPEC section 1's rule (``receiver.tools.scoring``):
data bits after de-stuffing, a missed packet counts half its bits, zero errors are quoted with
the bit count and the 95 % upper bound (rule of three), and every point carries its exact
Clopper-Pearson 95 % interval.

Methods (columns of every table; those without a shipped model are skipped and listed):

- ``none``: standardise and threshold;
- ``mlp``, ``cae2``, ``cae3``: the ONNX models, chosen automatically by exposure (nearest
  training ESR) as the receiver does; with ``each_model`` the exposure grid also runs every
  cae model at every exposure (``cae2[444us]``, ...);
- ``mlse``: the Viterbi detector with timing, gain and offset estimated from the frame;
- ``mlse-cal``: the same, with the exposure self-calibration (mismatch grid only);
- ``mlse-bound``: the same detector given the true channel (true exposure and chip period, the
  frame's true chip phase, gain/offset/noise fitted to the true chips): a reference line, not a
  receiver; same preprocessing and packet decoder as the others.

    occ-eval --grid reduced --out build/bench     (make bench: a few minutes on 2 cores)
    occ-eval --grid full --out docs/report         (make report)
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from receiver.decoder import DecodeConfig, PacketDecoder
from receiver.equalizers import EQUALIZERS, model_topology
from receiver.equalizers.base import Equalized
from receiver.types import RoiSignal
from receiver.equalizers.mlse import Channel, MlseEqualizer, model_rows
from receiver.frontend.columns import combine_columns
from receiver.phy.link import LinkParams
from receiver.equalizers.models import available_models
from receiver.pipeline import FrameDecoder, FrameResult
from receiver.tools.simulate import SimConfig, Simulator

from receiver.tools.scoring import Score, clopper_pearson, score_packets

FEC_LIMIT = 3.8e-3
TRAINING_EXPOSURES = (161.0, 312.0, 444.0, 520.0, 633.0)
ALL_METHODS = ("none", "mlp", "cae2", "cae3", "cae1d", "cae1d-int8", "cae1d-lite", "cae1d-lite-int8", "mlse",
               "mlse-bound")
#: the paper's headline figures (Optics Express 2021, abstract and Table 4)
PAPER_FEC_SNR = {2.0: 1.0, 4.0: 5.0, 7.0: 9.0}  # ESR -> camera-domain SNR (dB) at the FEC limit
GEOMETRY = ("1920x1080 sensor, 30 fps, stored as 64 columns around the source (SimConfig.keep_columns(64)), "
            "source lit over rows 3-97 % of the height (source_rows=(0.03, 0.97)), 8-bit sRGB green plane, "
            "paper framing (62 line bits, 42 data bits per packet, about 620 rows)")


# --------------------------------------------------------------------------- grids
@dataclass
class Grid:
    name: str
    frames: int  # frames per scene
    exposures: tuple[float, ...]  # BER against exposure: true (and declared) exposures
    exposure_snr_db: float
    snr_exposures: tuple[float, ...]  # BER against SNR: at these exposures
    snrs: tuple[float, ...]
    mismatch: tuple[float, ...]  # declared = true x (1 + m)
    mismatch_exposure: float = 444.0
    mismatch_snr_db: float = 15.0
    methods: tuple[str, ...] = ALL_METHODS
    each_model: bool = True
    speed_frames: int = 100
    speed_distinct: int = 12
    reference_scenes: tuple[tuple[float, float], ...] = ((444.0, 10.0),)  # (exposure, SNR) in the SNR grid
    replay_frames: int = 8
    seed: int = 1


GRIDS: dict[str, Grid] = {
    "tiny": Grid("tiny", frames=3, exposures=(444.0,), exposure_snr_db=30.0, snr_exposures=(444.0,),
                 snrs=(10.0,), mismatch=(0.1,), methods=("none", "cae2", "mlse", "mlse-bound"),
                 each_model=False, speed_frames=3, speed_distinct=2, reference_scenes=((444.0, 10.0),),
                 replay_frames=2),
    "reduced": Grid("reduced", frames=24, exposures=(85.0, 161.0, 312.0, 444.0, 633.0, 800.0),
                    exposure_snr_db=30.0, snr_exposures=(161.0, 444.0, 633.0), snrs=(0.0, 5.0, 10.0, 20.0),
                    mismatch=(-0.1, 0.05, 0.1, 0.2), speed_frames=100,
                    reference_scenes=((444.0, 10.0), (633.0, 10.0))),
    "full": Grid("full", frames=150,
                 exposures=(85.0, 120.0, 161.0, 220.0, 312.0, 380.0, 444.0, 520.0, 633.0, 720.0, 800.0),
                 exposure_snr_db=30.0, snr_exposures=TRAINING_EXPOSURES,
                 snrs=(0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0, 25.0, 30.0),
                 mismatch=(-0.2, -0.1, -0.05, 0.05, 0.1, 0.2), speed_frames=200,
                 reference_scenes=((161.0, 10.0), (444.0, 10.0), (633.0, 10.0), (444.0, 4.0))),
}


def scene_config(exposure_us: float, snr_db: float | None, seed: int, declared_us: float | None = None) -> SimConfig:
    return SimConfig(link=LinkParams(exposure_us=exposure_us), snr_db=snr_db, seed=seed, source_rows=(0.03, 0.97),
                     declared_exposure_us=declared_us).keep_columns(64)


# --------------------------------------------------------------------------- the bound
class TrueChannelMlse:
    """The MLSE detector given the true channel of each frame (the known-channel bound).

    Exposure and chip period are the simulator's true ones; the chip phase comes from the
    transmitter's timeline; gain, offset and noise are a least-squares fit of the ROI's combined
    signal to the true chips.  Set :attr:`frame` before each ROI.
    """

    name = "mlse-bound"

    def __init__(self, sim: Simulator):
        self.sim = sim
        self.frame = 0
        self.detector = MlseEqualizer()

    def channel(self, roi: RoiSignal) -> Channel:
        sim = self.sim
        ts = sim.ts
        p = sim.chip_us / ts
        e = sim.cfg.link.exposure_us / ts
        t_roi = sim.row0_start_us(self.frame) + roi.row0 * ts
        x = (t_roi - sim.t0_us) / sim.chip_us  # chips from the cycle's start to ROI row 0's window
        jb = 2 * math.floor(x / 2)  # a bit's first chip at or before it
        c0 = (jb - x) * p  # rows, in (-2P, 0]
        n_bits = int(math.ceil((roi.rows + e) / (2 * p))) + 3
        chips = sim.stream[(jb + np.arange(2 * n_bits)) % sim.stream.size]
        valid = np.asarray(roi.valid, bool) & np.isfinite(roi.pixels).all(axis=1)
        y, _ = combine_columns(np.where(np.isfinite(roi.pixels), roi.pixels, 0.0).astype(np.float64), valid,
                               roi.column_weights)
        r = model_rows(chips, c0, p, e, roi.rows)
        a = np.stack([r[valid], np.ones(int(valid.sum()))], axis=1)
        (g, o), *_ = np.linalg.lstsq(a, y[valid], rcond=None)
        noise = float(np.std(y[valid] - (g * r[valid] + o)))
        return Channel(e, p, c0, float(g), float(o), max(noise, 1e-9))

    def equalize(self, roi: RoiSignal) -> Equalized:
        res = self.detector.detect(roi, self.channel(roi))
        return Equalized(values=res.chip_levels.astype(np.float32), valid=res.valid.copy(),
                         warnings=list(res.warnings), soft=res.row_reliability.astype(np.float32))


class BoundDecoder:
    """FrameDecoder's preprocessing and packet decoder around :class:`TrueChannelMlse`."""

    def __init__(self, scene, sim: Simulator):
        self.inner = FrameDecoder(scene, equalizer="none")  # its preprocessor and link handling
        self.eq = TrueChannelMlse(sim)
        self.scene = scene
        self._decoders: dict[LinkParams, PacketDecoder] = {}
        self.model_warning = None

    def decode(self, frame) -> FrameResult:
        t0 = time.perf_counter()
        link = self.inner.link_for(frame)
        pre = self.inner.preprocessor.process(frame, link)
        t1 = time.perf_counter()
        res = FrameResult(warnings=list(pre.warnings), col0=pre.col0, lit=pre.lit, exposure_us=link.exposure_us)
        if pre.roi is None:
            res.timings_ms = {"preprocess": 1e3 * (t1 - t0)}
            return res
        self.eq.frame = frame.index
        eq = self.eq.equalize(pre.roi)
        t2 = time.perf_counter()
        dec = self._decoders.get(link)
        if dec is None:
            dec = self._decoders[link] = PacketDecoder(link, self.scene.framing, DecodeConfig())
        d = dec.decode(eq, pre.roi.row0, frame.index, frame.timestamp_ns, lit=pre.roi.lit)
        t3 = time.perf_counter()
        res.packets, res.candidates, res.rejected = d.packets, d.candidates, d.rejected
        res.timings_ms = {"preprocess": 1e3 * (t1 - t0), "equalize": 1e3 * (t2 - t1), "decode": 1e3 * (t3 - t2)}
        return res


# --------------------------------------------------------------------------- running scenes
@dataclass
class Method:
    label: str  # column name in the report
    equalizer: str  # FrameDecoder equalizer, or "mlse-bound"
    model: Path | None = None  # forced model file
    calibrate: bool = False


def make_decoder(m: Method, scene, sim: Simulator, models_dir=None):
    if m.equalizer == "mlse-bound":
        return BoundDecoder(scene, sim)
    opts = None
    calibrate_every = 0
    if m.calibrate and m.equalizer == "mlse":
        from receiver.equalizers.calibration import ExposureCalibrator

        opts = {"calibrator": ExposureCalibrator(scene.link)}
    elif m.calibrate:
        calibrate_every = 5  # the pipeline's own self-calibration (model choice and decoder timing)
    return FrameDecoder(scene, equalizer=m.equalizer, model=m.model, models_dir=models_dir, equalizer_options=opts,
                        calibrate_every=calibrate_every)


def run_scene(grid_name: str, cfg: SimConfig, n_frames: int, methods: list[Method], models_dir=None) -> list[dict]:
    """Simulate one scene once, decode it with every method, score each; one row per method."""
    sim = Simulator(cfg)
    frames = [(sim.render(k), sim.truth_packets(k)) for k in range(n_frames)]
    truth = [t for _, ts in frames for t in ts]
    payloads = {"".join(map(str, p)) for p in sim.payloads}
    rows = []
    for m in methods:
        dec = make_decoder(m, cfg.scene(), sim, models_dir)
        decoded: list[dict] = []
        times: list[float] = []
        model_used: set[str] = set()
        for frame, _ in frames:
            t0 = time.perf_counter()
            r = dec.decode(frame)
            times.append(1e3 * (time.perf_counter() - t0))
            decoded += [p.to_dict() | ({"row_exact": p.row_exact} if p.row_exact is not None else {})
                        for p in r.packets]
            if r.model:
                model_used.add(r.model)
        s = score_packets(truth, decoded, payloads=payloads)
        rows.append(score_row(grid_name, m, cfg, n_frames, s, times, sorted(model_used),
                              getattr(dec, "model_warning", None)))
    return rows


def score_row(grid: str, m: Method, cfg: SimConfig, n_frames: int, s: Score, times: list[float],
              models: list[str], warning: str | None) -> dict:
    lo, hi = clopper_pearson(s.errors, s.bits) if s.bits else (float("nan"), float("nan"))
    return {
        "grid": grid, "method": m.label, "equalizer": m.equalizer, "model": " ".join(models),
        "true_exposure_us": cfg.link.exposure_us, "declared_exposure_us": cfg.declared_exposure,
        "esr": round(cfg.link.esr, 3), "snr_db": cfg.snr_db, "frames": n_frames, "packets": s.packets,
        "bits": s.bits, "errors": s.errors, "missed": s.missed, "false_packets": s.false_packets,
        "extra_packets": s.extra_packets, "packet_errors": s.packet_errors, "ber": s.ber,
        "ber_upper95": s.ber_upper95, "ber_cp_low": lo, "ber_cp_high": hi,
        "ms_per_frame": float(np.median(times)) if times else float("nan"), "describe": s.describe(),
        "warning": warning or "",
    }


def plan_methods(grid: Grid, models_dir=None) -> tuple[list[Method], list[Method], list[str]]:
    """(methods for every grid, extra per-model methods for the exposure grid, notes on what is missing)."""
    models = available_models(models_dir)
    have = {m.topology for m in models}
    notes = []
    base: list[Method] = []
    for name in grid.methods:
        if name == "mlse-bound":
            base.append(Method(name, name))
            continue
        topo = model_topology(name)
        if topo is not None and topo not in have:
            notes.append(f"`{name}`: no {topo} model in models/ yet; not evaluated")
            continue
        base.append(Method(name, name))
    extra: list[Method] = []
    if grid.each_model:
        for topo in ("cae2", "cae3"):
            ms = [m for m in models if m.topology == topo]
            if topo in [b.label for b in base] and len(ms) > 1:
                extra += [Method(f"{topo}[{m.exposure_us:g}us]", topo, Path(m.path)) for m in ms]
            elif len(ms) == 1 and topo in grid.methods:
                notes.append(f"`{topo}`: only one model ({Path(ms[0].path).name}); the automatic choice is that "
                             f"model at every exposure")
    missing_exp = [e for e in TRAINING_EXPOSURES if not any(abs(m.exposure_us - e) < 1 for m in models
                                                              if m.topology == "cae2")]
    if missing_exp and "cae2" in grid.methods:
        notes.append("cae2 models for " + ", ".join(f"{e:g}" for e in missing_exp) +
                     " us are not shipped yet; scenes there use the nearest model that is")
    return base, extra, notes


# --------------------------------------------------------------------------- the replay check
def replay_check(grid: Grid, out_dir: Path, methods: list[Method], models_dir=None) -> dict:
    """Write one scene as a capture dir, decode it with ``occ-rx --replay`` and in memory; compare."""
    from receiver.io.capture import read_truth
    from receiver.tools.simulate import write_capture

    cfg = scene_config(444.0, 15.0, grid.seed + 77)
    eq = "cae" if any(m.equalizer.startswith("cae") for m in methods) else "none"
    with tempfile.TemporaryDirectory(prefix="occ-eval-") as tmp:
        cap = write_capture(cfg, grid.replay_frames, Path(tmp) / "capture")
        env = dict(os.environ)
        if models_dir:
            env["OCC_RX_MODELS"] = str(models_dir)
        t0 = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(cap), "--equalizer", eq],
                              capture_output=True, text=True, env=env, timeout=600)
        dt = time.monotonic() - t0
        truth = read_truth(cap) or {"packets": []}
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.strip().startswith("{")]
    s = score_packets(truth["packets"], lines)
    sim = Simulator(cfg)
    dec = FrameDecoder(cfg.scene(), equalizer=eq, models_dir=models_dir)
    mem = []
    for k in range(grid.replay_frames):
        mem += [p.to_dict() for p in dec.decode(sim.render(k)).packets]
    key = lambda d: (int(d["frame"]), int(d["row"]), d["data_bits"])  # noqa: E731
    a, b = set(map(key, lines)), set(map(key, mem))
    same = sorted(map(key, lines)) == sorted(map(key, mem))
    diff = {"replay_only": sorted(a - b)[:10], "in_memory_only": sorted(b - a)[:10]}
    return {"equalizer": eq, "frames": grid.replay_frames, "returncode": proc.returncode, "packets": len(lines),
            "in_memory_packets": len(mem), "identical": same, "differences": diff, "score": s.describe(), "seconds": round(dt, 1),
            "stderr_tail": proc.stderr.strip().splitlines()[-3:] if proc.returncode else []}


# --------------------------------------------------------------------------- speed
def speed_part(grid: Grid, methods: list[Method], models_dir=None, progress=None) -> tuple[list[dict], str]:
    from receiver.tools.bench import format_table, platform_line, run_bench, synth_frames

    scene, frames = synth_frames(444.0, 20.0, grid.speed_distinct)
    eqs = [m.equalizer for m in methods if m.equalizer in EQUALIZERS]
    threads = sorted({1, os.cpu_count() or 1})
    results, paper_ms = run_bench(scene, frames, eqs, threads, grid.speed_frames, models_dir, progress=progress)
    rows = [r.to_dict(paper_ms.get(r.threads)) for r in results]
    head = (f"{len(frames)} distinct simulated 1920x1080 frames (444 us, 20 dB), decoded in turn, "
            f"{grid.speed_frames} timed frames per row; {platform_line()}")
    return rows, head + "\n\n" + format_table(results, paper_ms)


# --------------------------------------------------------------------------- writing
def write_csv(path: Path, rows: list[dict]) -> None:
    if not rows:
        path.write_text("")
        return
    keys = list(rows[0].keys())
    for r in rows[1:]:
        keys += [k for k in r if k not in keys]
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt_csv(r.get(k)) for k in keys})


def _fmt_csv(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(round(v, 8))
    return v


def read_csv(path: Path) -> list[dict]:
    with Path(path).open() as f:
        return list(csv.DictReader(f))


def ber_cell(r: dict) -> str:
    bits = int(r["bits"])
    if bits == 0:
        return "no packets"
    e = float(r["errors"])
    if e == 0:
        return f"0 / {bits:,} (< {3.0 / bits:.1e})"
    return f"{e / bits:.2e} ({e:g} / {bits:,})"


def _pivot(rows: list[dict], key, methods: list[str]) -> tuple[list, dict]:
    keys = sorted({key(r) for r in rows})
    cell = {(key(r), r["method"]): r for r in rows}
    return keys, cell


def md_table(rows: list[dict], key, key_head: list[str], key_fmt, methods: list[str]) -> str:
    keys, cell = _pivot(rows, key, methods)
    out = ["| " + " | ".join(key_head + methods) + " |", "|" + "---|" * (len(key_head) + len(methods))]
    for k in keys:
        vals = [ber_cell(cell[(k, m)]) if (k, m) in cell else "-" for m in methods]
        out.append("| " + " | ".join(key_fmt(k) + vals) + " |")
    return "\n".join(out)


def fec_crossing(points: list[tuple[float, float]]) -> float | None:
    """Lowest SNR at which the BER curve falls below the FEC limit and stays there (log-interpolated)."""
    pts = sorted(points)
    for i, (snr, ber) in enumerate(pts):
        if ber <= FEC_LIMIT and all(b <= FEC_LIMIT for _, b in pts[i:]):
            if i == 0:
                return snr if snr == pts[0][0] else None
            s0, b0 = pts[i - 1]
            lb0, lb1 = math.log10(max(b0, 1e-9)), math.log10(max(ber, 1e-9))
            lf = math.log10(FEC_LIMIT)
            return s0 + (snr - s0) * (lb0 - lf) / (lb0 - lb1) if lb0 != lb1 else snr
    return None


STYLE = {"none": ("tab:gray", "x", "-"), "mlp": ("tab:brown", "s", "-"), "cae2": ("tab:blue", "o", "-"),
         "cae3": ("tab:green", "^", "-"), "mlse": ("tab:red", "D", "-"), "mlse-cal": ("tab:orange", "P", "-"),
         "cae1d": ("tab:purple", "v", "-"), "cae1d-int8": ("tab:pink", "<", "-"), "cae-cal": ("tab:olive", "*", "-"),
         "cae1d-lite": ("tab:cyan", ">", "-"), "cae1d-lite-int8": ("darkcyan", "p", "-"),
         "mlse-bound": ("black", "", "--")}


def _plot_lines(ax, rows: list[dict], xkey: str, methods: list[str]) -> None:
    for m in methods:
        pts = sorted((float(r[xkey]), r) for r in rows if r["method"] == m and int(r["bits"]) > 0)
        if not pts:
            continue
        base = m.split("[")[0]
        color, marker, ls = STYLE.get(base, (None, ".", ":"))
        if "[" in m:
            color, ls = None, ":"
        xs = [x for x, _ in pts]
        ys = [max(float(r["ber"]), float(r["ber_upper95"]) if float(r["errors"]) == 0 else 0.0) for _, r in pts]
        zero = [float(r["errors"]) == 0 for _, r in pts]
        label = "MLSE, true channel (bound)" if m == "mlse-bound" else m
        ax.plot(xs, ys, ls=ls, color=color, marker=marker or None, label=label, lw=1.2, ms=5)
        zx = [x for x, z in zip(xs, zero) if z]
        zy = [y for y, z in zip(ys, zero) if z]
        if zx:
            ax.plot(zx, zy, ls="none", marker="v", mfc="white", color=color or "k", ms=7)
    ax.axhline(FEC_LIMIT, color="tab:purple", ls="-.", lw=1)
    ax.text(ax.get_xlim()[0], FEC_LIMIT * 1.15, " FEC limit 3.8e-3", color="tab:purple", fontsize=8, va="bottom")
    ax.set_yscale("log")
    ax.set_ylim(1e-5, 0.7)
    ax.grid(True, which="both", alpha=0.3)


def make_plots(out: Path, exp_rows, snr_rows, speed_rows, ref_rows, methods_all) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    if exp_rows:
        ms = [m for m in methods_all if any(r["method"] == m for r in exp_rows)]
        fig, ax = plt.subplots(figsize=(7.5, 4.8))
        _plot_lines(ax, exp_rows, "true_exposure_us", ms)
        for e in TRAINING_EXPOSURES:
            ax.axvline(e, color="0.85", lw=0.8, zorder=0)
        ax.set_xlabel("exposure (us); ESR = exposure / 94.5 us")
        ax.set_ylabel("BER (open triangles: 0 errors, plotted at the 95 % upper bound)")
        ax.set_title(f"BER against exposure, SNR {float(exp_rows[0]['snr_db']):g} dB (camera domain)")
        sec = ax.secondary_xaxis("top", functions=(lambda x: x / 94.5, lambda e: e * 94.5))
        sec.set_xlabel("ESR")
        ax.legend(fontsize=8, loc="upper left")
        fig.tight_layout()
        fig.savefig(out / "ber_vs_exposure.png", dpi=110)
        plt.close(fig)
        made.append("ber_vs_exposure.png")
    if snr_rows:
        exps = sorted({float(r["true_exposure_us"]) for r in snr_rows})
        ms = [m for m in methods_all if any(r["method"] == m for r in snr_rows)]
        ncol = min(3, len(exps))
        nrow = math.ceil(len(exps) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(4.6 * ncol, 3.8 * nrow), squeeze=False)
        for ax, e in zip(axes.flat, exps):
            _plot_lines(ax, [r for r in snr_rows if float(r["true_exposure_us"]) == e], "snr_db", ms)
            ax.set_title(f"{e:g} us (ESR {e / 94.5:.2f})", fontsize=10)
            ax.set_xlabel("camera-domain SNR (dB, SPEC 1)")
            ax.set_ylabel("BER")
        for ax in list(axes.flat)[len(exps):]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        fig.savefig(out / "ber_vs_snr.png", dpi=110)
        plt.close(fig)
        made.append("ber_vs_snr.png")
    if speed_rows and ref_rows:
        fig, ax = plt.subplots(figsize=(6.5, 4.5))
        one = {r["equalizer"]: r for r in speed_rows if int(r["threads"]) == 1}
        for r in ref_rows:
            sp = one.get(r["equalizer"])
            if not sp:
                continue
            base = r["method"]
            color, marker, _ = STYLE.get(base, (None, "o", "-"))
            ber = float(r["ber"]) if float(r["errors"]) > 0 else float(r["ber_upper95"])
            ax.plot(float(sp["median_ms"]), ber, marker=marker or "o", color=color, ls="none", ms=8,
                    mfc="white" if float(r["errors"]) == 0 else color)
            ax.annotate(f"{base} {float(r['true_exposure_us']):g}us/{float(r['snr_db']):g}dB",
                        (float(sp["median_ms"]), ber), fontsize=7, xytext=(4, 3), textcoords="offset points")
        if "paper" in one:
            ax.axvline(float(one["paper"]["median_ms"]), color="0.6", ls=":", lw=1)
            ax.text(float(one["paper"]["median_ms"]), 2e-5, " paper config", fontsize=7, color="0.4")
        ax.axhline(FEC_LIMIT, color="tab:purple", ls="-.", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(1e-5, 0.7)
        ax.set_xlabel("median decode time per 1920x1080 frame, 1 thread (ms)")
        ax.set_ylabel("BER at the reference scene (open: 0 errors, 95 % bound)")
        ax.set_title("speed against error")
        ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "speed_vs_ber.png", dpi=110)
        plt.close(fig)
        made.append("speed_vs_ber.png")
    return made


def machine_line() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = "no GPU"
    load = f", load average at the end {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    return (f"{platform.machine()} {platform.system()}, {os.cpu_count()} logical CPUs ({cpu}), {gpu}, "
            f"python {platform.python_version()}{load}")


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent.parent, timeout=10).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def write_report(out: Path, grid: Grid, meta: dict, exp_rows, snr_rows, mis_rows, speed_rows, speed_text,
                 replay, notes, methods_all, plots) -> Path:
    L: list[str] = []
    L.append(f"# occ-rx evaluation report ({grid.name} grid)\n")
    L.append(f"- made {meta['date']} on {meta['machine']}, commit `{meta['commit']}`, in {meta['seconds']:.0f} s "
             f"(`python -m trainer.evaluate --grid {grid.name}`)")
    L.append(f"- scenes: {GEOMETRY}; {grid.frames} frames per scene, seed {grid.seed}")
    L.append("- every scene goes through `receiver.pipeline.FrameDecoder` (the code `occ-rx --replay` runs); "
             "BER per SPEC section 1: data bits after de-stuffing of the truth packets, a missed packet counts "
             "half its bits; zero errors are quoted as `0 / bits (< 3/bits)`, the 95 % upper bound; the CSV "
             "files also hold the exact Clopper-Pearson 95 % interval of every point")
    L.append("- SNR: camera-domain, per pixel, in the decoding columns, DC included (SPEC section 1)")
    L.append("- `mlse-bound` is the same MLSE detector given the true channel (exposure, chip period, each "
             "frame's chip phase; gain/offset fitted to the true chips): a reference, not a receiver")
    if notes:
        L.append("\n**Not evaluated / caveats:**\n")
        L += [f"- {n}" for n in notes]
    L.append("\n## The paper's headline figures (for comparison)\n")
    L.append("| figure | paper (Jurado-Verdu et al. 2021, abstract / Table 4) | here |")
    L.append("|---|---|---|")
    L.append(f"| BER at high SNR up to ESR 7 | < 1e-5 | see BER against exposure (at {grid.frames} frames a point "
             f"resolves BER down to about 3 / bits, i.e. ~1e-3 to 1e-4, not 1e-5) |")
    fec = meta.get("fec", {})
    for esr, snr in PAPER_FEC_SNR.items():
        here = fec.get(esr, "")
        L.append(f"| SNR at the FEC limit, ESR {esr:g} | {snr:g} dB | {here} |")
    if replay:
        L.append("\n## Same path as `occ-rx --replay`\n")
        L.append(f"One scene (444 us, 15 dB, {replay['frames']} frames) written as a capture directory and decoded "
                 f"by a `python -m receiver.service.cli --replay DIR --equalizer {replay['equalizer']}` process: exit code "
                 f"{replay['returncode']}, {replay['packets']} packets, {replay['score']}; the in-memory decode "
                 f"of the same frames gave {replay['in_memory_packets']} packets; identical: "
                 f"**{'yes' if replay['identical'] else 'NO'}**.")
    if exp_rows:
        ms = [m for m in methods_all if any(r["method"] == m for r in exp_rows)]
        L.append(f"\n## BER against exposure (SNR {grid.exposure_snr_db:g} dB)\n")
        L.append("Models chosen automatically (nearest training ESR) unless the column names one. "
                 "Cells: BER (errors / bits).\n")
        L.append(md_table(exp_rows, lambda r: float(r["true_exposure_us"]), ["exposure us", "ESR"],
                          lambda k: [f"{k:g}", f"{k / 94.5:.2f}"], ms))
        if "ber_vs_exposure.png" in plots:
            L.append("\n![BER against exposure](ber_vs_exposure.png)")
        L.append("\nCSV: `ber_vs_exposure.csv`")
    if snr_rows:
        ms = [m for m in methods_all if any(r["method"] == m for r in snr_rows)]
        L.append("\n## BER against SNR\n")
        for e in sorted({float(r["true_exposure_us"]) for r in snr_rows}):
            L.append(f"\n### {e:g} us (ESR {e / 94.5:.2f})\n")
            sub = [r for r in snr_rows if float(r["true_exposure_us"]) == e]
            L.append(md_table(sub, lambda r: float(r["snr_db"]), ["SNR dB"], lambda k: [f"{k:g}"], ms))
        if meta.get("fec_table"):
            L.append("\n### SNR at which each method reaches the FEC limit (3.8e-3)\n")
            L.append(meta["fec_table"])
        if "ber_vs_snr.png" in plots:
            L.append("\n![BER against SNR](ber_vs_snr.png)")
        L.append("\nCSV: `ber_vs_snr.csv`")
    if mis_rows:
        ms = list(dict.fromkeys(r["method"] for r in mis_rows))
        L.append(f"\n## Exposure mismatch (true {grid.mismatch_exposure:g} us, {grid.mismatch_snr_db:g} dB)\n")
        L.append("The capture declares the exposure wrongly by the given amount; `cae-cal` (the default CAE) and "
                 "`mlse-cal` run the exposure self-calibration (`receiver.equalizers.calibration.ExposureCalibrator`; for "
                 "the CAE it also picks the model). `mlse-bound` knows the truth.\n")
        L.append(md_table(mis_rows, lambda r: float(r["declared_exposure_us"]), ["declared us", "off by"],
                          lambda k: [f"{k:g}", f"{100 * (k / grid.mismatch_exposure - 1):+.0f} %"], ms))
        L.append("\nCSV: `exposure_mismatch.csv`")
    if speed_rows:
        L.append("\n## Speed against error\n")
        L.append("Per-frame wall time through `FrameDecoder` (median and 95th percentile), per stage, with 1 "
                 "thread and with all threads (onnxruntime intra-op threads; the numpy equalizers are measured "
                 "once). `x paper`: median time / the `paper` row's at the same thread count, measured in the same "
                 "run (the rows take turns of 20 frames): the paper's configuration goes through the same receiver, "
                 "the same preprocessing, the cae2 ONNX model over six 256x16 windows per frame, the same sync and "
                 "decoding. MACs per frame are counted from the ONNX "
                 "graph (`receiver.tools.macs`) times the windows the equalizer sends per frame. Peak memory: tracemalloc "
                 "(Python and numpy allocations, not onnxruntime's arena). Same table as `occ-rx bench`.\n")
        L.append("```\n" + speed_text + "\n```")
        if meta.get("speed_ber_table"):
            L.append("\nBER of each equalizer at the reference scenes, beside its 1-thread time:\n")
            L.append(meta["speed_ber_table"])
        if "speed_vs_ber.png" in plots:
            L.append("\n![speed against error](speed_vs_ber.png)")
        L.append("\nCSV: `speed.csv`")
    L.append("\n## Reproduce\n")
    L.append(f"```\n.venv/bin/python -m trainer.evaluate --grid {grid.name} --out {meta['out_name']}\n```")
    path = out / "README.md"
    path.write_text("\n".join(L) + "\n")
    return path


# --------------------------------------------------------------------------- the whole run
def evaluate(grid: Grid, out: Path, models_dir=None, progress=print, replay: bool = True, speed: bool = True) -> dict:
    t_start = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    base, extra, notes = plan_methods(grid, models_dir)
    if not base:
        raise SystemExit("occ-eval: nothing to evaluate (no equalizer available)")
    labels = [m.label for m in base]
    scenes: list[tuple[str, SimConfig, list[Method]]] = []
    for e in grid.exposures:
        scenes.append(("exposure", scene_config(e, grid.exposure_snr_db, grid.seed), base + extra))
    for e in grid.snr_exposures:
        for s in grid.snrs:
            scenes.append(("snr", scene_config(e, s, grid.seed + int(s) + 1000), base))
    default_cae = EQUALIZERS["cae"][1]  # the receiver's default CAE, with and without self-calibration
    mis_methods = [m for m in base if m.equalizer in ("none", "cae2", "cae3", default_cae, "mlse", "mlse-bound", "mlp")]
    if any(m.equalizer == default_cae for m in base):
        mis_methods.insert(0, Method("cae-cal", default_cae, calibrate=True))
    if any(m.equalizer == "mlse" for m in base):
        mis_methods.insert(-1 if mis_methods[-1].equalizer == "mlse-bound" else len(mis_methods),
                           Method("mlse-cal", "mlse", calibrate=True))
    if grid.mismatch:
        e = grid.mismatch_exposure
        for off in (0.0, *grid.mismatch):
            scenes.append(("mismatch", scene_config(e, grid.mismatch_snr_db, grid.seed + 500, e * (1 + off)),
                           mis_methods))
    results: dict[str, list[dict]] = {"exposure": [], "snr": [], "mismatch": []}
    total_work = sum(len(ms) for _, _, ms in scenes)
    done = 0
    for i, (kind, cfg, ms) in enumerate(scenes):
        t0 = time.monotonic()
        rows = run_scene(kind, cfg, grid.frames, ms, models_dir)
        results[kind] += rows
        done += len(ms)
        el = time.monotonic() - t_start
        eta = el / done * (total_work - done)
        summary = ", ".join(f"{r['method']} {ber_cell(r)}" for r in rows)
        progress(f"[{i + 1}/{len(scenes)}] {kind}: {cfg.link.exposure_us:g} us (declared {cfg.declared_exposure:g}), "
                 f"{cfg.snr_db:g} dB: {summary} ({time.monotonic() - t0:.0f} s, ETA {eta / 60:.1f} min)")
    write_csv(out / "ber_vs_exposure.csv", results["exposure"])
    write_csv(out / "ber_vs_snr.csv", results["snr"])
    write_csv(out / "exposure_mismatch.csv", results["mismatch"])

    meta: dict = {}
    # FEC crossings
    fec_lines = ["| exposure us | ESR | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
    crossing: dict[tuple[float, str], float | None] = {}
    for e in sorted({float(r["true_exposure_us"]) for r in results["snr"]}):
        cells = []
        for m in labels:
            pts = [(float(r["snr_db"]), float(r["ber"])) for r in results["snr"]
                   if float(r["true_exposure_us"]) == e and r["method"] == m and r["bits"]]
            c = fec_crossing(pts) if pts else None
            crossing[(e, m)] = c
            cells.append("-" if not pts else (f"{c:.1f} dB" if c is not None else "not reached"))
        fec_lines.append(f"| {e:g} | {e / 94.5:.2f} | " + " | ".join(cells) + " |")
    if results["snr"]:
        meta["fec_table"] = "\n".join(fec_lines) + ("\n\nLog-interpolated between grid points; a method counts "
                                                    "from the lowest SNR after which it stays below the limit.")
        fec = {}
        for esr in PAPER_FEC_SNR:
            near = min({float(r["true_exposure_us"]) for r in results["snr"]}, key=lambda x: abs(x / 94.5 - esr))
            parts = [f"{m} {crossing[(near, m)]:.1f} dB" for m in labels
                     if crossing.get((near, m)) is not None and m != "none"]
            fec[esr] = f"at ESR {near / 94.5:.2f} ({near:g} us): " + (", ".join(parts) or "not reached on the grid")
        meta["fec"] = fec

    speed_rows: list[dict] = []
    speed_text = ""
    if speed:
        progress("speed: timing every equalizer on full 1920x1080 frames ...")
        speed_rows, speed_text = speed_part(grid, base, models_dir, progress=lambda s: progress("speed: " + s))
        write_csv(out / "speed.csv", speed_rows)
        ref_rows = [r for r in results["snr"]
                    if (float(r["true_exposure_us"]), float(r["snr_db"])) in set(grid.reference_scenes)]
        one = {r["equalizer"]: r for r in speed_rows if int(r["threads"]) == 1}
        lines = ["| equalizer | median ms (1 thread) | x paper | MACs/frame | " +
                 " | ".join(f"BER {e:g} us / {s:g} dB" for e, s in grid.reference_scenes) + " |",
                 "|---|---|---|---|" + "---|" * len(grid.reference_scenes)]
        for m in labels:
            sp = one.get(m)
            cells = []
            for e, s in grid.reference_scenes:
                rr = [r for r in ref_rows if r["method"] == m and float(r["true_exposure_us"]) == e
                      and float(r["snr_db"]) == s]
                cells.append(ber_cell(rr[0]) if rr else "-")
            t = f"{sp['median_ms']:.1f}" if sp else "- (reference only)"
            xp = f"{sp['x_paper']:.2f}" if sp and sp.get("x_paper") is not None else "-"
            macs = f"{sp['macs_per_frame']:,}" if sp and sp.get("macs_per_frame") else "-"
            lines.append(f"| {m} | {t} | {xp} | {macs} | " + " | ".join(cells) + " |")
        meta["speed_ber_table"] = "\n".join(lines)
    else:
        ref_rows = []
    rep = replay_check(grid, out, base, models_dir) if replay else None
    if rep:
        progress(f"replay check: {rep['packets']} packets via occ-rx --replay, identical to in-memory: {rep['identical']}")
    plots = make_plots(out, results["exposure"], results["snr"], speed_rows, ref_rows,
                       labels + [m.label for m in extra])
    meta.update(date=_dt.datetime.now().strftime("%Y-%m-%d %H:%M"), machine=machine_line(), commit=git_commit(),
                seconds=time.monotonic() - t_start, out_name=str(out))
    report = write_report(out, grid, meta, results["exposure"], results["snr"], results["mismatch"], speed_rows,
                          speed_text, rep, notes, labels + [m.label for m in extra], plots)
    (out / "summary.json").write_text(json.dumps({"grid": asdict(grid), "meta": {k: v for k, v in meta.items()},
                                                  "notes": notes, "replay": rep}, indent=1, default=str))
    progress(f"report: {report} ({meta['seconds']:.0f} s)")
    return {"results": results, "speed": speed_rows, "replay": rep, "notes": notes, "report": report}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="occ-eval",
        description="Evaluate the receiver on simulated scenes: BER against exposure and SNR, exposure mismatch, "
                    "every equalizer side by side, and speed against error. Writes README.md (tables), CSV files "
                    "and PNG plots into --out.",
        epilog="grids: tiny (seconds, for tests), reduced (a few minutes on 2 cores: make bench), "
               "full (an hour or more: make report)")
    p.add_argument("--grid", choices=sorted(GRIDS), default="reduced", help="which grid (default reduced)")
    p.add_argument("--out", default="build/bench", help="report folder (default build/bench)")
    p.add_argument("--frames", type=int, default=None, help="frames per scene (overrides the grid's)")
    p.add_argument("--speed-frames", type=int, default=None, help="timed frames per speed row (overrides the grid's)")
    p.add_argument("--methods", nargs="+", default=None,
                   help=f"methods to evaluate (default: the grid's; from {', '.join(ALL_METHODS)})")
    p.add_argument("--models-dir", default=None, help="models directory (default: the shipped models/)")
    p.add_argument("--no-speed", action="store_true", help="skip the speed part")
    p.add_argument("--no-replay", action="store_true", help="skip the occ-rx --replay check")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    a = p.parse_args(argv)
    grid = GRIDS[a.grid]
    if a.frames is not None:
        if a.frames < 1:
            p.error("--frames must be at least 1")
        grid = replace(grid, frames=a.frames)
    if a.speed_frames is not None:
        grid = replace(grid, speed_frames=max(1, a.speed_frames))
    if a.methods:
        bad = [m for m in a.methods if m not in ALL_METHODS]
        if bad:
            p.error(f"unknown method(s) {', '.join(bad)}; choose from {', '.join(ALL_METHODS)}")
        grid = replace(grid, methods=tuple(a.methods))

    def progress(msg: str) -> None:
        if not a.quiet:
            print(f"occ-eval: {msg}", file=sys.stderr, flush=True)

    import logging

    logging.getLogger("occ-rx").setLevel(logging.ERROR)
    evaluate(grid, Path(a.out), a.models_dir, progress, replay=not a.no_replay, speed=not a.no_speed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
