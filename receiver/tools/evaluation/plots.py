"""occ-eval's PNG plots, drawn from the rows of its CSV files (so a report can be re-plotted without re-running).

Needs matplotlib, an optional extra (``pip install 'occ-rx[plots]'``); it is imported here only,
when a plot is drawn, and its absence is one clear error (:class:`PlotsUnavailable`).

Readability: each figure is a set of small panels with a few series each (never 20 under one
legend), the legends sit outside the data, and points carry no free-floating text labels.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from receiver.tools.evaluation.grids import FEC_LIMIT, TRAINING_EXPOSURES
from receiver.tools.evaluation.report import CSV_FILES, read_csv, reference_rows

STYLE = {"none": ("tab:gray", "x", "-"), "mlp": ("tab:brown", "s", "-"), "cae2": ("tab:blue", "o", "-"),
         "cae3": ("tab:green", "^", "-"), "mlse": ("tab:red", "D", "-"), "mlse-cal": ("tab:orange", "P", "-"),
         "cae1d": ("tab:purple", "v", "-"), "cae1d-int8": ("tab:pink", "<", "-"), "cae-cal": ("tab:olive", "*", "-"),
         "cae1d-lite": ("tab:cyan", ">", "-"), "cae1d-lite-int8": ("darkcyan", "p", "-"),
         "mlse-bound": ("black", "", "--")}
REFERENCE = "mlse-bound"  # drawn in every panel, as the line to compare with
PNGS = ("ber_vs_exposure.png", "ber_vs_snr.png", "speed_vs_ber.png")


class PlotsUnavailable(RuntimeError):
    """matplotlib is not installed."""


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise PlotsUnavailable("the plots need matplotlib: pip install 'occ-rx[plots]' (or matplotlib)") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _label(m: str) -> str:
    return "MLSE, true channel (bound)" if m == REFERENCE else m


def _plot_lines(ax: Any, rows: list[dict], xkey: str, methods: list[str]) -> None:
    for m in methods:
        pts = sorted((float(r[xkey]), r) for r in rows if r["method"] == m and int(r["bits"]) > 0)
        if not pts:
            continue
        color, marker, ls = STYLE.get(m.split("[")[0], (None, ".", ":"))
        if "[" in m:  # one shipped model at every exposure: its own colour, dotted
            color, marker, ls = None, "o", ":"
        xs = [x for x, _ in pts]
        ys = [max(float(r["ber"]), float(r["ber_upper95"]) if float(r["errors"]) == 0 else 0.0) for _, r in pts]
        line, = ax.plot(xs, ys, ls=ls, color=color, marker=marker or None, label=_label(m), lw=1.2, ms=4)
        zero = [(x, y) for (x, r), y in zip(pts, ys) if float(r["errors"]) == 0]
        if zero:  # 0 errors: an open triangle at the 95 % upper bound
            ax.plot(*zip(*zero), ls="none", marker="v", mfc="white", color=line.get_color(), ms=6)
    ax.axhline(FEC_LIMIT, color="tab:purple", ls="-.", lw=1)
    ax.set_yscale("log")
    ax.set_ylim(1e-5, 0.7)
    ax.grid(True, which="both", alpha=0.3)


def exposure_panels(methods: list[str]) -> list[tuple[str, list[str]]]:
    """The methods of the BER-against-exposure figure in panels of a few series each (the bound in every one)."""
    plain = [m for m in methods if "[" not in m and m != REFERENCE]
    panels = [("paper's CAEs, MLP and baselines", [m for m in plain if not m.startswith("cae1d")]),
              ("column-combining CAEs", [m for m in plain if m.startswith("cae1d")])]
    for topo in dict.fromkeys(m.split("[")[0] for m in methods if "[" in m):
        panels.append((f"{topo}: each shipped model at every exposure",
                       ([topo] if topo in methods else []) + [m for m in methods if m.startswith(topo + "[")]))
    ref = [REFERENCE] if REFERENCE in methods else []
    return [(title, ms + ref) for title, ms in panels if ms]


def _grid_of_axes(plt: Any, n: int, ncol: int, size: tuple[float, float]) -> tuple[Any, list[Any]]:
    ncol = max(1, min(ncol, n))
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(size[0] * ncol, size[1] * nrow), squeeze=False,
                             layout="constrained")
    flat = list(axes.flat)
    for ax in flat[n:]:
        ax.axis("off")
    return fig, flat[:n]


def plot_ber_vs_exposure(out: Path, rows: list[dict], methods: list[str]) -> str:
    plt = _pyplot()
    panels = exposure_panels([m for m in methods if any(r["method"] == m for r in rows)])
    fig, axes = _grid_of_axes(plt, len(panels), 2, (6.2, 4.6))
    for ax, (title, ms) in zip(axes, panels):
        _plot_lines(ax, rows, "true_exposure_us", ms)
        for e in TRAINING_EXPOSURES:
            ax.axvline(e, color="0.85", lw=0.8, zorder=0)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("exposure (us); ESR = exposure / 94.5 us (grey: training exposures)")
        ax.set_ylabel("BER")
        sec = ax.secondary_xaxis("top", functions=(lambda x: x / 94.5, lambda e: e * 94.5))
        sec.set_xlabel("ESR", fontsize=8)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=3, frameon=False)
    fig.suptitle(f"BER against exposure, SNR {float(rows[0]['snr_db']):g} dB (camera domain); open triangles: "
                 f"0 errors, at the 95 % upper bound; dash-dot: FEC limit 3.8e-3", fontsize=10)
    fig.savefig(out / "ber_vs_exposure.png", dpi=110)
    plt.close(fig)
    return "ber_vs_exposure.png"


def _shared_legend(fig: Any, axes: list[Any]) -> None:
    handles: dict[str, Any] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="outside right center", fontsize=8, frameon=False)


def plot_ber_vs_snr(out: Path, rows: list[dict], methods: list[str]) -> str:
    plt = _pyplot()
    exps = sorted({float(r["true_exposure_us"]) for r in rows})
    ms = [m for m in methods if any(r["method"] == m for r in rows)]
    fig, axes = _grid_of_axes(plt, len(exps), 3, (4.4, 3.6))
    for ax, e in zip(axes, exps):
        _plot_lines(ax, [r for r in rows if float(r["true_exposure_us"]) == e], "snr_db", ms)
        ax.set_title(f"{e:g} us (ESR {e / 94.5:.2f})", fontsize=10)
        ax.set_xlabel("camera-domain SNR (dB)")
        ax.set_ylabel("BER")
    _shared_legend(fig, axes)
    fig.suptitle("BER against SNR; open triangles: 0 errors, at the 95 % upper bound; dash-dot: FEC limit",
                 fontsize=10)
    fig.savefig(out / "ber_vs_snr.png", dpi=110)
    plt.close(fig)
    return "ber_vs_snr.png"


def plot_speed_vs_ber(out: Path, speed_rows: list[dict], ref_rows: list[dict]) -> str:
    """One panel per reference scene: each equalizer's 1-thread time against its BER there."""
    plt = _pyplot()
    one = {r["equalizer"]: r for r in speed_rows if int(r["threads"]) == 1}
    scenes = sorted({(float(r["true_exposure_us"]), float(r["snr_db"])) for r in ref_rows})
    fig, axes = _grid_of_axes(plt, len(scenes), 2, (5.0, 3.8))
    for ax, (e, s) in zip(axes, scenes):
        for r in ref_rows:
            sp = one.get(r["equalizer"])
            if not sp or (float(r["true_exposure_us"]), float(r["snr_db"])) != (e, s):
                continue
            color, marker, _ = STYLE.get(r["method"], (None, "o", "-"))
            zero = float(r["errors"]) == 0
            ber = float(r["ber_upper95"]) if zero else float(r["ber"])
            ax.plot(float(sp["median_ms"]), ber, marker=marker or "o", color=color, ls="none", ms=8,
                    mfc="white" if zero else color, label=r["method"])
        if "paper" in one:
            ax.axvline(float(one["paper"]["median_ms"]), color="0.6", ls=":", lw=1, label="paper's configuration")
        ax.axhline(FEC_LIMIT, color="tab:purple", ls="-.", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(1e-5, 0.7)
        ax.set_title(f"{e:g} us (ESR {e / 94.5:.2f}), {s:g} dB", fontsize=10)
        ax.set_xlabel("median ms per 1920x1080 frame, 1 thread")
        ax.set_ylabel("BER")
        ax.grid(True, which="both", alpha=0.3)
    _shared_legend(fig, axes)
    fig.suptitle("speed against error at the reference scenes (open: 0 errors, at the 95 % upper bound)",
                 fontsize=10)
    fig.savefig(out / "speed_vs_ber.png", dpi=110)
    plt.close(fig)
    return "speed_vs_ber.png"


def make_plots(out: Path, exp_rows: list[dict], snr_rows: list[dict], speed_rows: list[dict],
               ref_rows: list[dict], methods_all: list[str]) -> list[str]:
    """Every plot the rows allow; returns the file names written."""
    made = []
    if exp_rows:
        made.append(plot_ber_vs_exposure(out, exp_rows, methods_all))
    if snr_rows:
        made.append(plot_ber_vs_snr(out, snr_rows, methods_all))
    if speed_rows and ref_rows:
        made.append(plot_speed_vs_ber(out, speed_rows, ref_rows))
    return made


def replot(out: Path) -> list[str]:
    """Draw a report folder's plots again from its CSV files and summary.json (no scene is decoded)."""
    out = Path(out)
    summary = out / "summary.json"
    if not summary.is_file():
        raise FileNotFoundError(f"{out}: no summary.json; not a report folder written by occ-eval")
    grid = json.loads(summary.read_text())["grid"]
    rows = {k: read_csv(out / name) if (out / name).is_file() and (out / name).stat().st_size else []
            for k, name in CSV_FILES.items()}
    ref_rows = reference_rows(rows["snr"], grid.get("reference_scenes", []))
    methods = list(dict.fromkeys(r["method"] for r in rows["exposure"] + rows["snr"]))
    return make_plots(out, rows["exposure"], rows["snr"], rows["speed"], ref_rows, methods)
