"""The dense evaluation grid and the validation table (issue 12, items 3 and 6).

``occ-rx validate`` measures every equalizer it is given on occ-sim scenes over exposure x row
period, and at each point searches the SNR at which it holds:

* exposure every 25 us from 85 to 785 us (29 points), at the row periods of three camera table
  entries (IMX219 1080p 18.904 us, IMX477 2028x1080 15.167 us, IMX708 2304x1296 13.361 us);
* at each point and method: 20 dB first, then 5 dB steps down while the BER stays at or below the
  FEC limit (3.8e-3) or up until it does, then 1 dB steps between the last failing and the first
  passing SNR (so the FEC crossing is known to 1 dB);
* every cell holds at least ``--min-bits`` data bits (frames are added 20 at a time, 18-bit
  packets, source over 90 % of the rows, 48 columns kept), scored per SPEC (a missed packet counts
  half its bits);
* frames of one (exposure, row period, SNR) are simulated once and decoded by every method; the
  seed is derived from the point, so no scene is the training generator's.

Every cell is appended to ``OUT/cells.jsonl`` as it finishes: a run that is stopped resumes where it
was (cells already there are not measured again).  From the cells it writes ``OUT/validation.json``
(the table ``--equalizer auto`` reads; ``--install`` copies it to ``models/validation.json``) and
``OUT/README.md`` with BER against exposure as a picture (matplotlib, if installed) and the SNR at
the FEC limit beside each method's ms per frame.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from receiver.tools.evaluation.report import cpu_model
from receiver.tools.grid_report import FEC_LIMIT, HOLD_BER, fec_crossing, holds, passes, threshold, write_report
EXPOSURES = tuple(float(e) for e in range(85, 801, 25))
ROW_PERIODS = {"imx219-1080p": None, "imx477-2028x1080": None, "imx708-2304x1296": None}  # filled from the table
METHODS = ("none", "cae1d-lite-int8", "cae", "mlse")
SNR_RANGE = (0.0, 30.0)
FORMAT = "occ-validation/1"


def row_periods(names=None) -> dict[str, float]:
    from receiver.phy.sensors import lookup

    return {lookup(n).name: lookup(n).row_period_us for n in (names or ROW_PERIODS)}


@dataclass(frozen=True)
class Point:
    exposure_us: float
    row_period_us: float
    camera: str

    def key(self, snr_db: float, method: str) -> str:
        return f"{self.camera}|{self.exposure_us:g}|{snr_db:g}|{method}"


def scene(point: Point, snr_db: float, seed: int, columns: int = 48):
    """The point's occ-sim scene: 18-bit packets, the source over 90 % of the rows, ``columns`` wide."""
    from receiver.phy.framing import Framing
    from receiver.phy.link import LinkParams
    from receiver.tools.simulate import SimConfig

    return SimConfig(link=LinkParams(point.row_period_us, point.exposure_us), framing=Framing(data_bits=18),
                     snr_db=snr_db, source_rows=(0.05, 0.95), seed=seed).keep_columns(columns)


def point_seed(point: Point, snr_db: float) -> int:
    return 100_000 + int(point.exposure_us) * 1_000 + int(round(point.row_period_us * 10)) * 7 + int(snr_db * 10)


def _table_preprocessing():
    from receiver.frontend.binning import BinningConfig
    from receiver.frontend.preprocess import PreprocessConfig

    return PreprocessConfig(binning=BinningConfig(enabled=False))


# The table's cells are ROIs of 16 of the source's columns each, at the cell's SNR: the key `auto` looks its
# choice up by is the SNR of the ROI it decodes, which the column binning raises on a noisy wide source
# (receiver/frontend/binning.py).  A cell measured with the binning on would be keyed by the scene's SNR
# instead, and `auto` would read it as an ROI that noisy holding: so the cells are measured without it.
TABLE_PREPROCESSING = _table_preprocessing()


class FrameStore:
    """Simulated frames of one point, per SNR, grown on demand to hold ``min_bits`` data bits (``columns``: the
    source's width, the table's 48 unless a benchmark asks for a wider one; ``seed``: each SNR's seed)."""

    def __init__(self, point: Point, min_bits: int, max_frames: int = 400, columns: int = 48,
                 seed: Callable[[Point, float], int] = point_seed):
        self.point, self.min_bits, self.max_frames = point, min_bits, max_frames
        self.columns, self.seed = columns, seed
        self._frames: dict[float, tuple[list, object]] = {}

    def get(self, snr_db: float):
        if snr_db not in self._frames:
            from receiver.tools.simulate import Simulator

            cfg = scene(self.point, snr_db, self.seed(self.point, snr_db), self.columns)
            sim = Simulator(cfg)
            frames, bits, k = [], 0, 0
            while bits < self.min_bits and k < self.max_frames:
                for _ in range(20):
                    frames.append((sim.render(k), sim.truth_packets(k)))
                    bits += sum(len(t["data_bits"]) for t in frames[-1][1])
                    k += 1
            self._frames[snr_db] = (frames, cfg)
        return self._frames[snr_db]


def measure(store: FrameStore, snr_db: float, method: str, models_dir=None, table=None,
            preprocess_config=None) -> dict:
    """One cell: decode the point's frames at ``snr_db`` with ``method``; BER, counts and ms per frame.
    ``preprocess_config``: another preprocessing than the table's (which has the column binning off); the cell
    then also says how many source columns each ROI column averaged at most (``binned``)."""
    from receiver.pipeline import FrameDecoder
    from receiver.tools.scoring import score_packets

    frames, cfg = store.get(snr_db)
    kw: dict = {"models_dir": models_dir,
                "preprocess_config": TABLE_PREPROCESSING if preprocess_config is None else preprocess_config}
    if table is not None:
        kw["validation"] = table
    dec = FrameDecoder(cfg.scene(), equalizer=method, **kw)
    truth, got, times, models, choices = [], [], [], set(), set()
    binned = 1
    for frame, tr in frames:
        t0 = time.perf_counter()
        res = dec.decode(frame)
        times.append(time.perf_counter() - t0)
        binned = max(binned, dec.preprocessor.binning.factor)
        truth += tr
        got += [p.to_dict() for p in res.packets]
        if res.model:
            models.add(res.model)
        if getattr(res, "equalizer", None):
            choices.add(res.equalizer)
    s = score_packets(truth, got)
    times.sort()
    cell: dict = {
        "camera": store.point.camera, "exposure_us": store.point.exposure_us,
        "row_period_us": store.point.row_period_us, "snr_db": snr_db, "method": method,
        "esr": cfg.link.esr, "rows_per_chip": cfg.link.rows_per_chip,
        "frames": len(frames), "bits": s.bits, "errors": s.errors, "ber": s.ber if s.bits else None,
        "packets": s.packets, "missed": s.missed, "false_packets": s.false_packets,
        "ms_per_frame": round(1e3 * sum(times) / max(len(times), 1), 3),
        "ms_median": round(1e3 * times[len(times) // 2], 3) if times else None,
        "models": sorted(models), "chosen": sorted(choices),
        # where and when: cells of one table may come from several runs, and their ms only compare within one
        "cpu": cpu_model(platform.machine()), "date": time.strftime("%Y-%m-%d", time.gmtime()),
    }
    if preprocess_config is not None:
        cell["binned"] = binned
    return cell


class Cache:
    def __init__(self, path: Path):
        self.path = path
        self.cells: dict[str, dict] = {}
        if path.exists():
            for line in path.read_text().splitlines():
                if line.strip():
                    try:
                        c = json.loads(line)
                    except json.JSONDecodeError:
                        continue  # a line cut short by a stopped run
                    self.cells[self.key(c)] = c

    @staticmethod
    def key(c: dict) -> str:
        return f"{c['camera']}|{c['exposure_us']:g}|{c['snr_db']:g}|{c['method']}"

    def add(self, c: dict) -> None:
        self.cells[self.key(c)] = c
        with open(self.path, "a") as f:
            f.write(json.dumps(c) + "\n")


def search(point: Point, method: str, store: FrameStore, cache: Cache, *, start=20.0, step=5.0, fine=1.0,
           fixed: list[float] | None = None, models_dir=None, table=None, progress=None) -> list[dict]:
    """Cells of one (point, method): the fixed SNRs, or the FEC-crossing search."""
    done: dict[float, dict] = {}

    def at(snr: float) -> dict:
        snr = float(snr)
        if snr in done:
            return done[snr]
        k = point.key(snr, method)
        c = cache.cells.get(k)
        if c is None:
            c = measure(store, snr, method, models_dir, table)
            cache.add(c)
            if progress:
                progress(f"{point.camera} {point.exposure_us:g} us {snr:g} dB {method}: BER "
                         f"{c['ber'] if c['ber'] is not None else float('nan'):.2e} of {c['bits']} bits, "
                         f"{c['false_packets']} false, {c['ms_per_frame']:.1f} ms/frame")
        done[snr] = c
        return c

    if fixed is not None:
        for s in fixed:
            at(s)
        return list(done.values())
    lo, hi = SNR_RANGE
    s = start
    if passes(at(s)):
        while s - step >= lo and passes(at(s - step)):
            s -= step
        fail = s - step if s - step >= lo else None
        good = s
    else:
        while s + step <= hi and not passes(at(s + step)):
            s += step
        if s + step > hi:
            return list(done.values())  # fails at every SNR up to the top
        fail, good = s, s + step
    if fail is not None:
        x = fail + fine
        while x < good - 1e-9:
            if passes(at(x)):
                break
            x += fine
    # the 1e-3 criterion at 1 dB above the FEC crossing is what auto relies on: measure it if missing
    return list(done.values())


def summarize(cells: list[dict]) -> dict:
    """The validation table: per method and point, the SNR thresholds and the 20 dB figures (of the cells
    given: :func:`make_table` leaves ``auto``'s out)."""
    by: dict[tuple, list[dict]] = {}
    for c in cells:
        by.setdefault((c["method"], c["camera"], c["exposure_us"]), []).append(c)
    methods: dict[str, dict] = {}
    for (m, cam, exp), cs in sorted(by.items()):
        at20 = next((c for c in cs if c["snr_db"] == 20.0), None)
        entry = methods.setdefault(m, {"points": [], "ms_per_frame": []})
        entry["points"].append({
            "camera": cam, "exposure_us": exp, "row_period_us": cs[0]["row_period_us"],
            "esr": round(cs[0]["esr"], 4), "rows_per_chip": round(cs[0]["rows_per_chip"], 4),
            "snr_fec_db": fec_crossing(cs), "snr_hold_db": threshold(cs, holds),
            "snrs_measured": sorted(c["snr_db"] for c in cs),
            "ber_20db": at20["ber"] if at20 else None, "bits_20db": at20["bits"] if at20 else None,
            "false_20db": at20["false_packets"] if at20 else None,
            "min_bits": min(c["bits"] for c in cs),
        })
        entry["ms_per_frame"] += [c["ms_per_frame"] for c in cs]
    for entry in methods.values():
        ms = sorted(entry["ms_per_frame"])
        entry["ms_per_frame"] = ms[len(ms) // 2] if ms else None
    return methods


def machine_line() -> str:
    cpu = cpu_model(platform.machine())
    load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    return f"{platform.machine()}, {os.cpu_count()} logical CPUs ({cpu}), no GPU, shared{load}"


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parents[2], timeout=10).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def keep_card_notes(installed: dict, table: dict) -> list[str]:
    """Carry the installed table's card notes (keys this tool does not write: a hand-written note on how
    some cells were measured, the list of ``--update`` runs) into ``table``'s card; the keys kept.

    Only for a table re-made from the same cells (``--report-only``): a new grid would make such notes
    stale, and an ``--update`` run merges into the installed card anyway."""
    card = table["card"]
    kept = [k for k in installed.get("card", {}) if k not in card]
    for k in kept:
        card[k] = installed["card"][k]
    return kept


def make_table(cells: list[dict], argv: list[str], min_bits: int) -> dict:
    """The validation table (``validation.json``'s content) of the measured cells (``auto``'s own cells,
    which check the table, are neither a row of it nor counted in its card)."""
    cells = [c for c in cells if c["method"] != "auto"]
    return {
        "format": FORMAT,
        "card": {
            "how": "occ-sim scenes (sRGB 8-bit, 18-bit packets, source over 90 % of the rows, 48 columns, "
                   "seeds derived from each point, never the training generator's), decoded by occ-rx's "
                   "FrameDecoder; BER per SPEC section 1 (a missed packet counts half its bits). "
                   "snr_fec_db: SNR at which the BER reaches the FEC limit 3.8e-3 (log-interpolated between "
                   "the last failing and first passing measured SNR, 1 dB apart); snr_hold_db: lowest measured "
                   "SNR from which every measured SNR up has BER <= 1e-3 and no wrong packet (neither a false packet nor a packet with a wrong bit); null: not reached "
                   "up to 30 dB. ms_per_frame: median decode time of one 1080 x 48 frame, this machine.",
            "command": "occ-rx validate " + " ".join(argv),
            "machine": machine_line(),
            "commit": git_commit(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "min_bits_per_cell": min(c["bits"] for c in cells) if cells else 0,
            "bits_per_cell_target": min_bits,
            "cells": len(cells),
            "fec_limit": FEC_LIMIT,
            "hold_ber": HOLD_BER,
            "symbol_us": 94.5,
        },
        "methods": summarize(cells),
    }


def retime(table: dict, periods: dict[str, float], frames: int, progress=None, exposure_us: float = 444.0) -> dict:
    """Replace each method's ``ms_per_frame`` by its median over the same frames (``frames`` a point, one point
    per camera at ``exposure_us``, 20 dB), the methods taking turns frame by frame; the card says how."""
    from receiver.pipeline import FrameDecoder

    methods = sorted(table["methods"])
    times: dict[str, list[float]] = {m: [] for m in methods}
    for cam, ts in periods.items():
        pt = Point(exposure_us, ts, cam)
        cfg = scene(pt, 20.0, point_seed(pt, 20.0))
        from receiver.tools.simulate import Simulator

        sim = Simulator(cfg)
        decs = {m: FrameDecoder(cfg.scene(), equalizer=m, preprocess_config=TABLE_PREPROCESSING) for m in methods}
        for k in range(frames):
            fr = sim.render(k)
            # the order rotates frame by frame: the method that decodes a frame first meets it out of the caches
            # (it was just rendered), which made the first in a fixed order look the costliest (cae 2.2 against
            # cae+mlse 1.9 ms, the same network on frames it decodes whole)
            shift = k % len(methods)
            for m in methods[shift:] + methods[:shift]:
                t0 = time.perf_counter()
                decs[m].decode(fr)
                if k:  # each decoder's first frame builds its sessions: not counted
                    times[m].append(time.perf_counter() - t0)
    for m in methods:
        t = sorted(times[m])
        table["methods"][m]["ms_per_frame"] = round(1e3 * t[len(t) // 2], 3)
        if progress:
            progress(f"retime {m}: {table['methods'][m]['ms_per_frame']} ms per frame (median of {len(t)})")
    table["card"]["ms_per_frame"] = (f"median decode time of one 1080 x 48 frame, re-measured for every method in one "
                                     f"run ({frames} frames at {exposure_us:g} us, 20 dB, at each of "
                                     f"{', '.join(periods)}; the methods in turns, their order rotating frame by "
                                     f"frame), {machine_line()}, "
                                     f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}")
    return table


def merge_tables(old: dict, new: dict, methods: list[str]) -> dict:
    """``old`` with the rows of ``methods`` taken from ``new``; the card keeps ``old``'s provenance and lists
    the update (its command, commit, date, machine and cells) under ``updates``."""
    if old.get("format") != FORMAT:
        raise SystemExit(f"occ-rx validate: the shipped table is not {FORMAT}; rerun without --update")
    merged = json.loads(json.dumps(old))
    for m in methods:
        if m in new["methods"]:
            merged["methods"][m] = new["methods"][m]
    c = new["card"]
    merged["card"].setdefault("updates", []).append(
        {"methods": [m for m in methods if m in new["methods"]], "command": c["command"], "commit": c["commit"],
         "date": c["date"], "machine": c["machine"], "cells": c["cells"],
         "min_bits_per_cell": c["min_bits_per_cell"]})
    merged["card"]["min_bits_per_cell"] = min(merged["card"]["min_bits_per_cell"], c["min_bits_per_cell"])
    return merged


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(
        prog="occ-rx validate",
        description="Measure equalizers over exposure x row period x SNR on occ-sim scenes; write the validation "
                    "table that --equalizer auto reads, and a report. Resumable: cells already in OUT/cells.jsonl "
                    "are not measured again.")
    p.add_argument("--out", default="build/grid", help="output folder (default build/grid)")
    p.add_argument("--methods", nargs="+", default=list(METHODS), help="equalizers (default: none cae1d-lite-int8 cae mlse)")
    p.add_argument("--cameras", nargs="+", default=list(ROW_PERIODS),
                   help="camera table entries whose row periods are measured (default: imx219-1080p "
                        "imx477-2028x1080 imx708-2304x1296)")
    p.add_argument("--exposures", nargs="+", type=float, default=list(EXPOSURES),
                   help="exposures in us (default: 85 to 785 every 25)")
    p.add_argument("--snr", nargs="+", type=float, default=None,
                   help="measure only these SNRs (default: search each method's FEC crossing, 1 dB steps)")
    p.add_argument("--min-bits", type=int, default=1600, help="data bits per cell at least (default 1600)")
    p.add_argument("--install", action="store_true", help="copy validation.json to the shipped models/")
    p.add_argument("--update", action="store_true",
                   help="with --install: replace only the rows of --methods in the shipped table (the other "
                        "methods keep their rows and provenance; the card lists the update)")
    p.add_argument("--report-only", action="store_true", help="measure nothing: table and report from the cache")
    p.add_argument("--retime", type=int, default=0, metavar="FRAMES",
                   help="time every method of the table on the same FRAMES frames of three points (one per camera, "
                        "444 us), in turns, and take those medians as the table's ms_per_frame (the cost auto "
                        "orders by), so that cells measured at other times and loads do not decide it; with --install "
                        "--update: every method of the installed table")
    p.add_argument("-q", "--quiet", action="store_true")
    a = p.parse_args(argv)
    import logging

    logging.getLogger("occ-rx").setLevel(logging.ERROR)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Cache(out / "cells.jsonl")
    try:
        periods = row_periods(a.cameras)
    except ValueError as e:
        p.error(str(e))
    progress = None if a.quiet else (lambda msg: print(f"occ-rx validate: {msg}", file=sys.stderr, flush=True))
    if not a.report_only:
        for cam, ts in periods.items():
            for exp in a.exposures:
                pt = Point(float(exp), ts, cam)
                store = FrameStore(pt, a.min_bits)
                for m in a.methods:
                    search(pt, m, store, cache, fixed=a.snr, progress=progress)
    cells = list(cache.cells.values())
    table = make_table(cells, argv, a.min_bits)
    from receiver.equalizers.models import default_models_dir

    dest = default_models_dir() / "validation.json"
    merged = None
    if a.install and a.update and dest.is_file():
        merged = merge_tables(json.loads(dest.read_text()), table, a.methods)
    if a.retime:
        # with --update, every method of the merged table, so that all its costs come from one run
        retime(merged if merged is not None else table, periods, a.retime, progress)
        if merged is not None:
            for m in table["methods"]:
                table["methods"][m]["ms_per_frame"] = merged["methods"][m]["ms_per_frame"]
            table["card"]["ms_per_frame"] = merged["card"]["ms_per_frame"]
    (out / "validation.json").write_text(json.dumps(table, indent=1) + "\n")  # once, with the timings it ships
    write_report(out, cells, table)
    if a.install:
        shipped = merged if merged is not None else table
        if merged is None and a.report_only and dest.is_file():
            kept = keep_card_notes(json.loads(dest.read_text()), shipped)
            if kept and progress:
                progress(f"kept the installed card's notes on the same cells: {', '.join(kept)}")
        dest.write_text(json.dumps(shipped, indent=1) + "\n")
        if progress:
            progress(f"installed {dest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
