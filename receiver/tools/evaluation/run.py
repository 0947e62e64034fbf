"""Running occ-eval: the scenes of a grid through every method, the replay check, the speed part, the CLI.

Every scene is simulated by :mod:`receiver.tools.simulate` and decoded by the receiver's own
:class:`~receiver.pipeline.FrameDecoder`, frame by frame, in memory; the known-channel bound is
the same FrameDecoder given a :class:`TrueChannelMlse` equalizer.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import logging
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from receiver.equalizers import DEFAULT_CAE, EQUALIZERS, model_topology
from receiver.equalizers.base import Equalized
from receiver.equalizers.calibration import ExposureCalibrator
from receiver.equalizers.mlse import Channel, MlseEqualizer, model_rows
from receiver.equalizers.models import available_models
from receiver.frontend.columns import combine_columns
from receiver.io.capture import read_truth
from receiver.pipeline import FrameDecoder
from receiver.tools.bench import format_table, platform_line, run_bench, synth_frames
from receiver.tools.evaluation import plots
from receiver.tools.evaluation.grids import ALL_METHODS, GRIDS, TRAINING_EXPOSURES, Grid, scene_config
from receiver.tools.evaluation.report import (CSV_FILES, ber_cell, fec_summary, git_commit, machine_line,
                                              reference_rows, speed_ber_table, write_csv, write_report)
from receiver.tools.scoring import Score, clopper_pearson, score_packets
from receiver.tools.simulate import SimConfig, Simulator, write_capture
from receiver.types import RoiSignal, SceneInfo

Progress = Callable[[str], None]


# --------------------------------------------------------------------------- the bound
class TrueChannelMlse:
    """The MLSE detector given the true channel of each frame (the known-channel bound).

    Exposure and chip period are the simulator's true ones; the chip phase comes from the
    transmitter's timeline; gain, offset and noise are a least-squares fit of the ROI's combined
    signal to the true chips.  Set :attr:`frame` before each frame is decoded.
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
        y, _ = combine_columns(np.where(np.isfinite(roi.pixels), roi.pixels, 0.0).astype(np.float64), valid)
        r = model_rows(chips, c0, p, e, roi.rows)
        a = np.stack([r[valid], np.ones(int(valid.sum()))], axis=1)
        (g, o), *_ = np.linalg.lstsq(a, y[valid], rcond=None)
        noise = float(np.std(y[valid] - (g * r[valid] + o)))
        return Channel(e, p, c0, float(g), float(o), max(noise, 1e-9))

    def equalize(self, roi: RoiSignal) -> Equalized:
        res = self.detector.detect(roi, self.channel(roi))
        return Equalized(values=res.chip_levels.astype(np.float32), valid=res.valid.copy(),
                         warnings=list(res.warnings))


# --------------------------------------------------------------------------- running scenes
@dataclass
class Method:
    label: str  # column name in the report
    equalizer: str  # FrameDecoder equalizer, or "mlse-bound"
    model: Path | None = None  # forced model file
    calibrate: bool = False


def make_decoder(m: Method, scene: SceneInfo, sim: Simulator, models_dir: str | Path | None = None) -> FrameDecoder:
    if m.equalizer == "mlse-bound":
        return FrameDecoder(scene, equalizer=TrueChannelMlse(sim))
    opts = None
    calibrate_every = 0
    if m.calibrate and m.equalizer == "mlse":
        opts = {"calibrator": ExposureCalibrator(scene.link)}
    elif m.calibrate:
        calibrate_every = 5  # the pipeline's own self-calibration (model choice and decoder timing)
    return FrameDecoder(scene, equalizer=m.equalizer, model=m.model, models_dir=models_dir, equalizer_options=opts,
                        calibrate_every=calibrate_every)


def run_scene(grid_name: str, cfg: SimConfig, n_frames: int, methods: list[Method],
              models_dir: str | Path | None = None) -> list[dict]:
    """Simulate one scene once, decode it with every method, score each; one row per method."""
    sim = Simulator(cfg)
    frames = [(sim.render(k), sim.truth_packets(k)) for k in range(n_frames)]
    truth = [t for _, ts in frames for t in ts]
    payloads = {"".join(map(str, p)) for p in sim.payloads}
    rows = []
    for m in methods:
        dec = make_decoder(m, cfg.scene(), sim, models_dir)
        bound = dec.equalizer if isinstance(dec.equalizer, TrueChannelMlse) else None
        decoded: list[dict] = []
        times: list[float] = []
        model_used: set[str] = set()
        for frame, _ in frames:
            if bound is not None:
                bound.frame = frame.index
            t0 = time.perf_counter()
            r = dec.decode(frame)
            times.append(1e3 * (time.perf_counter() - t0))
            decoded += [p.to_dict() | ({"row_exact": p.row_exact} if p.row_exact is not None else {})
                        for p in r.packets]
            if r.model:
                model_used.add(r.model)
        s = score_packets(truth, decoded, payloads=payloads)
        rows.append(score_row(grid_name, m, cfg, n_frames, s, times, sorted(model_used), dec.model_warning))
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


def plan_methods(grid: Grid, models_dir: str | Path | None = None) -> tuple[list[Method], list[Method], list[str]]:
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


def mismatch_methods(base: list[Method]) -> list[Method]:
    """The methods of the exposure-mismatch grid: the default CAE and the MLSE also with self-calibration."""
    default_cae = DEFAULT_CAE
    ms = [m for m in base if m.equalizer in ("none", "cae2", "cae3", default_cae, "mlse", "mlse-bound", "mlp")]
    if any(m.equalizer == default_cae for m in base):
        ms.insert(0, Method("cae-cal", default_cae, calibrate=True))
    if any(m.equalizer == "mlse" for m in base):
        ms.insert(-1 if ms[-1].equalizer == "mlse-bound" else len(ms), Method("mlse-cal", "mlse", calibrate=True))
    return ms


def grid_scenes(grid: Grid, base: list[Method], extra: list[Method]) -> list[tuple[str, SimConfig, list[Method]]]:
    """(kind, scene, methods) for every scene of the grid: exposure, SNR and mismatch parts."""
    scenes: list[tuple[str, SimConfig, list[Method]]] = []
    for e in grid.exposures:
        scenes.append(("exposure", scene_config(e, grid.exposure_snr_db, grid.seed), base + extra))
    for e in grid.snr_exposures:
        for s in grid.snrs:
            scenes.append(("snr", scene_config(e, s, grid.seed + int(s) + 1000), base))
    if grid.mismatch:
        e, ms = grid.mismatch_exposure, mismatch_methods(base)
        for off in (0.0, *grid.mismatch):
            scenes.append(("mismatch", scene_config(e, grid.mismatch_snr_db, grid.seed + 500, e * (1 + off)), ms))
    return scenes


# --------------------------------------------------------------------------- the replay check
def replay_check(grid: Grid, methods: list[Method], models_dir: str | Path | None = None) -> dict:
    """Write one scene as a capture dir, decode it with ``occ-rx --replay`` and in memory; compare."""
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

    def key(d: dict) -> tuple[int, int, str]:
        return int(d["frame"]), int(d["row"]), d["data_bits"]

    a, b = set(map(key, lines)), set(map(key, mem))
    same = sorted(map(key, lines)) == sorted(map(key, mem))
    diff = {"replay_only": sorted(a - b)[:10], "in_memory_only": sorted(b - a)[:10]}
    return {"equalizer": eq, "frames": grid.replay_frames, "returncode": proc.returncode, "packets": len(lines),
            "in_memory_packets": len(mem), "identical": same, "differences": diff, "score": s.describe(),
            "seconds": round(dt, 1), "stderr_tail": proc.stderr.strip().splitlines()[-3:] if proc.returncode else []}


# --------------------------------------------------------------------------- speed
def speed_part(grid: Grid, methods: list[Method], models_dir: str | Path | None = None,
               progress: Progress | None = None) -> tuple[list[dict], str]:
    scene, frames = synth_frames(444.0, 20.0, grid.speed_distinct)
    eqs = [m.equalizer for m in methods if m.equalizer in EQUALIZERS]
    threads = sorted({1, os.cpu_count() or 1})
    results, paper_ms = run_bench(scene, frames, eqs, threads, grid.speed_frames, models_dir, progress=progress)
    rows = [r.to_dict(paper_ms.get(r.threads)) for r in results]
    head = (f"{len(frames)} distinct simulated 1920x1080 frames (444 us, 20 dB), decoded in turn, "
            f"{grid.speed_frames} timed frames per row; {platform_line()}")
    return rows, head + "\n\n" + format_table(results, paper_ms)


# --------------------------------------------------------------------------- the whole run
def run_grid(grid: Grid, scenes: list[tuple[str, SimConfig, list[Method]]], models_dir: str | Path | None,
             progress: Progress) -> dict[str, list[dict]]:
    """Every scene through its methods, with progress and an ETA; rows by kind."""
    t_start = time.monotonic()
    results: dict[str, list[dict]] = {"exposure": [], "snr": [], "mismatch": []}
    total_work = sum(len(ms) for _, _, ms in scenes)
    done = 0
    for i, (kind, cfg, ms) in enumerate(scenes):
        t0 = time.monotonic()
        rows = run_scene(kind, cfg, grid.frames, ms, models_dir)
        results[kind] += rows
        done += len(ms)
        eta = (time.monotonic() - t_start) / done * (total_work - done)
        summary = ", ".join(f"{r['method']} {ber_cell(r)}" for r in rows)
        progress(f"[{i + 1}/{len(scenes)}] {kind}: {cfg.link.exposure_us:g} us (declared {cfg.declared_exposure:g}), "
                 f"{cfg.snr_db:g} dB: {summary} ({time.monotonic() - t0:.0f} s, ETA {eta / 60:.1f} min)")
    return results


def draw_plots(out: Path, results: dict[str, list[dict]], grid: Grid, labels: list[str],
               progress: Progress) -> list[str]:
    try:
        return plots.make_plots(out, results["exposure"], results["snr"], results["speed"],
                                reference_rows(results["snr"], grid.reference_scenes), labels)
    except plots.PlotsUnavailable as e:
        progress(f"no plots: {e}")
        return []


def evaluate(grid: Grid, out: Path, models_dir: str | Path | None = None, progress: Progress = print,
             replay: bool = True, speed: bool = True) -> dict:
    t_start = time.monotonic()
    out.mkdir(parents=True, exist_ok=True)
    base, extra, notes = plan_methods(grid, models_dir)
    if not base:
        raise SystemExit("occ-eval: nothing to evaluate (no equalizer available)")
    labels = [m.label for m in base]
    results = run_grid(grid, grid_scenes(grid, base, extra), models_dir, progress)
    for kind in ("exposure", "snr", "mismatch"):
        write_csv(out / CSV_FILES[kind], results[kind])
    results["speed"] = []
    meta: dict = fec_summary(results["snr"], labels)
    speed_text = ""
    if speed:
        progress("speed: timing every equalizer on full 1920x1080 frames ...")
        results["speed"], speed_text = speed_part(grid, base, models_dir, progress=lambda s: progress("speed: " + s))
        write_csv(out / CSV_FILES["speed"], results["speed"])
        meta["speed_ber_table"] = speed_ber_table(results["speed"], reference_rows(results["snr"],
                                                                                    grid.reference_scenes), grid, labels)
    rep = replay_check(grid, base, models_dir) if replay else None
    if rep:
        progress(f"replay check: {rep['packets']} packets via occ-rx --replay, identical to in-memory: {rep['identical']}")
    methods_all = labels + [m.label for m in extra]
    made = draw_plots(out, results, grid, methods_all, progress)
    meta.update(date=_dt.datetime.now().strftime("%Y-%m-%d %H:%M"), machine=machine_line(), commit=git_commit(),
                seconds=time.monotonic() - t_start, out_name=str(out))
    report = write_report(out, grid, meta, results, speed_text, rep, notes, methods_all, made)
    (out / "summary.json").write_text(json.dumps({"grid": asdict(grid), "meta": dict(meta), "notes": notes,
                                                  "replay": rep}, indent=1, default=str))
    progress(f"report: {report} ({meta['seconds']:.0f} s)")
    return {"results": results, "speed": results["speed"], "replay": rep, "notes": notes, "report": report}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="occ-eval",
        description="Evaluate the receiver on simulated scenes: BER against exposure and SNR, exposure mismatch, "
                    "every equalizer side by side, and speed against error. Writes README.md (tables), CSV files "
                    "and PNG plots into --out.",
        epilog="grids: tiny (seconds, for tests), reduced (a few minutes on 2 cores: make bench), "
               "full (15 minutes or more on 2 cores: make report). The plots need matplotlib "
               "(pip install 'occ-rx[plots]').")
    p.add_argument("--grid", choices=sorted(GRIDS), default="reduced", help="which grid (default reduced)")
    p.add_argument("--out", default="build/bench", help="report folder (default build/bench)")
    p.add_argument("--frames", type=int, default=None, help="frames per scene (overrides the grid's)")
    p.add_argument("--speed-frames", type=int, default=None, help="timed frames per speed row (overrides the grid's)")
    p.add_argument("--methods", nargs="+", default=None,
                   help=f"methods to evaluate (default: the grid's; from {', '.join(ALL_METHODS)})")
    p.add_argument("--models-dir", default=None, help="models directory (default: the shipped models/)")
    p.add_argument("--no-speed", action="store_true", help="skip the speed part")
    p.add_argument("--no-replay", action="store_true", help="skip the occ-rx --replay check")
    p.add_argument("--replot", metavar="DIR", default=None,
                   help="only draw the plots of an existing report folder again, from its CSV files")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    return p


def grid_from_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> Grid:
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
    return grid


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)

    def progress(msg: str) -> None:
        if not a.quiet:
            print(f"occ-eval: {msg}", file=sys.stderr, flush=True)

    if a.replot:
        try:
            made = plots.replot(Path(a.replot))
        except (plots.PlotsUnavailable, FileNotFoundError) as e:
            print(f"occ-eval: error: {e}", file=sys.stderr)
            return 2
        progress(f"replotted {', '.join(made) or 'nothing (no rows)'} in {a.replot}")
        return 0
    grid = grid_from_args(p, a)
    logging.getLogger("occ-rx").setLevel(logging.ERROR)
    evaluate(grid, Path(a.out), a.models_dir, progress, replay=not a.no_replay, speed=not a.no_speed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
