"""occ-eval's written output: CSV files (read back by the plots and the tests), Markdown tables, the report."""

from __future__ import annotations

import csv
import math
import os
import platform
import subprocess
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from receiver.tools.evaluation.grids import FEC_LIMIT, GEOMETRY, PAPER_FEC_SNR, Grid

CSV_FILES = {"exposure": "ber_vs_exposure.csv", "snr": "ber_vs_snr.csv", "mismatch": "exposure_mismatch.csv",
             "speed": "speed.csv"}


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


def _fmt_csv(v: Any) -> Any:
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


def md_table(rows: list[dict], key: Callable[[dict], Any], key_head: list[str], key_fmt: Callable[[Any], list[str]],
             methods: list[str]) -> str:
    keys = sorted({key(r) for r in rows})
    cell = {(key(r), r["method"]): r for r in rows}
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


def fec_summary(snr_rows: list[dict], labels: list[str]) -> dict[str, Any]:
    """The report's FEC-limit table (``fec_table``) and, per paper ESR, the nearest exposure's crossings (``fec``)."""
    if not snr_rows:
        return {}
    lines = ["| exposure us | ESR | " + " | ".join(labels) + " |", "|---|---|" + "---|" * len(labels)]
    crossing: dict[tuple[float, str], float | None] = {}
    exposures = sorted({float(r["true_exposure_us"]) for r in snr_rows})
    for e in exposures:
        cells = []
        for m in labels:
            pts = [(float(r["snr_db"]), float(r["ber"])) for r in snr_rows
                   if float(r["true_exposure_us"]) == e and r["method"] == m and r["bits"]]
            c = fec_crossing(pts) if pts else None
            crossing[(e, m)] = c
            cells.append("-" if not pts else (f"{c:.1f} dB" if c is not None else "not reached"))
        lines.append(f"| {e:g} | {e / 94.5:.2f} | " + " | ".join(cells) + " |")
    fec = {}
    for esr in PAPER_FEC_SNR:
        near = min(exposures, key=lambda x: abs(x / 94.5 - esr))
        parts = [f"{m} {c:.1f} dB" for m in labels if (c := crossing.get((near, m))) is not None and m != "none"]
        fec[esr] = f"at ESR {near / 94.5:.2f} ({near:g} us): " + (", ".join(parts) or "not reached on the grid")
    return {"fec_table": "\n".join(lines) + ("\n\nLog-interpolated between grid points; a method counts "
                                             "from the lowest SNR after which it stays below the limit."),
            "fec": fec}


def reference_rows(snr_rows: list[dict], scenes: Iterable[Sequence[float]]) -> list[dict]:
    """The SNR grid's rows at the reference scenes, (exposure, SNR) pairs: the BER side of speed against error."""
    keep = {(float(e), float(s)) for e, s in scenes}
    return [r for r in snr_rows if (float(r["true_exposure_us"]), float(r["snr_db"])) in keep]


def speed_ber_table(speed_rows: list[dict], ref_rows: list[dict], grid: Grid, labels: list[str]) -> str:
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
    return "\n".join(lines)


def cpu_model(default: str) -> str:
    """The CPU's model name from /proc/cpuinfo, or ``default`` where there is none."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return default


def machine_line() -> str:
    cpu = cpu_model(platform.processor() or platform.machine())
    gpu = "no GPU"
    load = f", load average at the end {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
    return (f"{platform.machine()} {platform.system()}, {os.cpu_count()} logical CPUs ({cpu}), {gpu}, "
            f"python {platform.python_version()}{load}")


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, timeout=10).stdout.strip() or "?"
    except (OSError, subprocess.SubprocessError):
        return "?"


def _present(methods_all: list[str], rows: list[dict]) -> list[str]:
    return [m for m in methods_all if any(r["method"] == m for r in rows)]


def _head(grid: Grid, meta: dict, notes: list[str]) -> list[str]:
    L = [f"# occ-rx evaluation report ({grid.name} grid)\n",
         f"- made {meta['date']} on {meta['machine']}, commit `{meta['commit']}`, in {meta['seconds']:.0f} s "
         f"(`occ-eval --grid {grid.name}`)",
         f"- scenes: {GEOMETRY}; {grid.frames} frames per scene, seed {grid.seed}",
         "- every scene goes through `receiver.pipeline.FrameDecoder` (the code `occ-rx --replay` runs); "
         "BER as docs/spec.md defines it: data bits after de-stuffing of the truth packets, a missed packet counts "
         "half its bits; zero errors are quoted as `0 / bits (< 3/bits)`, the 95 % upper bound; the CSV "
         "files also hold the exact Clopper-Pearson 95 % interval of every point",
         "- SNR: camera-domain, per pixel, in the decoding columns, DC included (docs/spec.md)",
         "- `mlse-bound` is the same MLSE detector given the true channel (exposure, chip period, each "
         "frame's chip phase; gain/offset fitted to the true chips): a reference, not a receiver"]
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
        L.append(f"| SNR at the FEC limit, ESR {esr:g} | {snr:g} dB | {fec.get(esr, '')} |")
    return L


def _replay(replay: dict) -> list[str]:
    return ["\n## Same path as `occ-rx --replay`\n",
            f"One scene (444 us, 15 dB, {replay['frames']} frames) written as a capture directory and decoded "
            f"by a `python -m receiver.service.cli --replay DIR --equalizer {replay['equalizer']}` process: exit code "
            f"{replay['returncode']}, {replay['packets']} packets, {replay['score']}; the in-memory decode "
            f"of the same frames gave {replay['in_memory_packets']} packets; identical: "
            f"**{'yes' if replay['identical'] else 'NO'}**."]


def _exposure(grid: Grid, rows: list[dict], methods_all: list[str], plots: list[str]) -> list[str]:
    L = [f"\n## BER against exposure (SNR {grid.exposure_snr_db:g} dB)\n",
         "Models chosen automatically (nearest training ESR) unless the column names one. "
         "Cells: BER (errors / bits).\n",
         md_table(rows, lambda r: float(r["true_exposure_us"]), ["exposure us", "ESR"],
                  lambda k: [f"{k:g}", f"{k / 94.5:.2f}"], _present(methods_all, rows))]
    if "ber_vs_exposure.png" in plots:
        L.append("\n![BER against exposure](ber_vs_exposure.png)")
    L.append("\nCSV: `ber_vs_exposure.csv`")
    return L


def _snr(rows: list[dict], meta: dict, methods_all: list[str], plots: list[str]) -> list[str]:
    ms = _present(methods_all, rows)
    L = ["\n## BER against SNR\n"]
    for e in sorted({float(r["true_exposure_us"]) for r in rows}):
        L.append(f"\n### {e:g} us (ESR {e / 94.5:.2f})\n")
        sub = [r for r in rows if float(r["true_exposure_us"]) == e]
        L.append(md_table(sub, lambda r: float(r["snr_db"]), ["SNR dB"], lambda k: [f"{k:g}"], ms))
    if meta.get("fec_table"):
        L.append("\n### SNR at which each method reaches the FEC limit (3.8e-3)\n")
        L.append(meta["fec_table"])
    if "ber_vs_snr.png" in plots:
        L.append("\n![BER against SNR](ber_vs_snr.png)")
    L.append("\nCSV: `ber_vs_snr.csv`")
    return L


def _mismatch(grid: Grid, rows: list[dict]) -> list[str]:
    ms = list(dict.fromkeys(r["method"] for r in rows))
    return [f"\n## Exposure mismatch (true {grid.mismatch_exposure:g} us, {grid.mismatch_snr_db:g} dB)\n",
            "The capture declares the exposure wrongly by the given amount; `cae-cal` (the default CAE) and "
            "`mlse-cal` run the exposure self-calibration (`receiver.equalizers.calibration.ExposureCalibrator`; for "
            "the CAE it also picks the model). `mlse-bound` knows the truth.\n",
            md_table(rows, lambda r: float(r["declared_exposure_us"]), ["declared us", "off by"],
                     lambda k: [f"{k:g}", f"{100 * (k / grid.mismatch_exposure - 1):+.0f} %"], ms),
            "\nCSV: `exposure_mismatch.csv`"]


def _speed(speed_text: str, meta: dict, plots: list[str]) -> list[str]:
    L = ["\n## Speed against error\n",
         "Per-frame wall time through `FrameDecoder` (median and 95th percentile), per stage, with 1 "
         "thread and with all threads (onnxruntime intra-op threads; the numpy equalizers are measured "
         "once). `x paper`: median time / the `paper` row's at the same thread count, measured in the same "
         "run (the rows take turns of 20 frames): the paper's configuration goes through the same receiver, "
         "the same preprocessing, the cae2 ONNX model over six 256x16 windows per frame, the same sync and "
         "decoding. MACs per frame are counted from the ONNX "
         "graph (`receiver.tools.macs`) times the windows the equalizer sends per frame. Peak memory: tracemalloc "
         "(Python and numpy allocations, not onnxruntime's arena). Same table as `occ-rx bench`.\n",
         "```\n" + speed_text + "\n```"]
    if meta.get("speed_ber_table"):
        L.append("\nBER of each equalizer at the reference scenes, beside its 1-thread time:\n")
        L.append(meta["speed_ber_table"])
    if "speed_vs_ber.png" in plots:
        L.append("\n![speed against error](speed_vs_ber.png)")
    L.append("\nCSV: `speed.csv`")
    return L


def write_report(out: Path, grid: Grid, meta: dict, results: dict[str, list[dict]], speed_text: str,
                 replay: dict | None, notes: list[str], methods_all: list[str], plots: list[str]) -> Path:
    """README.md of the report folder; ``results`` holds the rows of ``CSV_FILES``' keys."""
    L = _head(grid, meta, notes)
    if replay:
        L += _replay(replay)
    if results.get("exposure"):
        L += _exposure(grid, results["exposure"], methods_all, plots)
    if results.get("snr"):
        L += _snr(results["snr"], meta, methods_all, plots)
    if results.get("mismatch"):
        L += _mismatch(grid, results["mismatch"])
    if results.get("speed"):
        L += _speed(speed_text, meta, plots)
    L.append("\n## Reproduce\n")
    L.append(f"```\n.venv/bin/occ-eval --grid {grid.name} --out {meta['out_name']}\n"
             f".venv/bin/occ-eval --replot {meta['out_name']}     # the plots again, from the CSV files\n```")
    path = out / "README.md"
    path.write_text("\n".join(L) + "\n")
    return path
