"""The report of ``occ-rx validate``: OUT/README.md and OUT/ber_vs_exposure.png from the cells."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

FEC_LIMIT = 3.8e-3  # hard-decision FEC limit (7 % overhead), as the paper and docs/evaluation.md use
HOLD_BER = 1e-3  # "holds": BER at or below this and no wrong packet published


def passes(cell: dict, limit: float = FEC_LIMIT) -> bool:
    return bool(cell["bits"]) and cell["ber"] is not None and cell["ber"] <= limit and (
        limit > HOLD_BER or cell["false_packets"] == 0)


def wrong_bits(cell: dict) -> float:
    """Bit errors in the packets that were published (a missed packet's half bits left out): a packet
    matched to its truth packet but with wrong bits is a wrong packet published too."""
    if cell.get("errors") is None:
        return 0.0  # a cell that counts no errors (only its BER) cannot tell
    per_packet = cell["bits"] / cell["packets"] if cell.get("packets") else 0.0
    return max(0.0, float(cell["errors"]) - 0.5 * per_packet * cell.get("missed", 0))


def holds(cell: dict) -> bool:
    """BER <= 1e-3 and no wrong packet published: neither a false packet nor a packet with a wrong bit
    (since 2026-12-24; the cells of a CAE at ESR 7 had published packets with wrong bits at 6e-4)."""
    return passes(cell, HOLD_BER) and cell["false_packets"] == 0 and wrong_bits(cell) < 0.25


def threshold(cells: list[dict], ok) -> float | None:
    """Lowest measured SNR from which every measured SNR up passes ``ok``; None if the top fails."""
    pts = sorted(cells, key=lambda c: c["snr_db"])
    best = None
    for c in reversed(pts):
        if not ok(c):
            break
        best = c["snr_db"]
    return best


def fec_crossing(cells: list[dict]) -> float | None:
    """SNR at the FEC limit, log-interpolated between the last failing and first passing SNR."""
    pts = sorted(cells, key=lambda c: c["snr_db"])
    t = threshold(pts, passes)
    if t is None:
        return None
    below = [c for c in pts if c["snr_db"] < t]
    if not below:
        return t
    lo = below[-1]
    hi = next(c for c in pts if c["snr_db"] == t)
    b0, b1 = math.log10(max(lo["ber"] or 0.5, 1e-6)), math.log10(max(hi["ber"] or 0.0, 1e-6))
    lf = math.log10(FEC_LIMIT)
    if b0 <= b1:
        return t
    return round(lo["snr_db"] + (t - lo["snr_db"]) * (b0 - lf) / (b0 - b1), 2)



REFERENCE_ESR = (1.7, 3.3, 4.7, 6.7)


def _ber(c: dict | None) -> str:
    if c is None or not c["bits"]:
        return "-"
    mark = f" ({c['false_packets']} wrong)" if c["false_packets"] else ""
    if c["errors"] == 0:
        return f"0 / {c['bits']:,}{mark}"
    return f"{c['ber']:.1e}{mark}"


def _plot(out: Path, cells: list[dict], cameras: list[str], methods: list[str]) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, axes = plt.subplots(1, len(cameras), figsize=(5.2 * len(cameras), 4.2), sharey=True, squeeze=False)
    for ax, cam in zip(axes[0], cameras):
        for m in methods:
            pts = sorted((c["exposure_us"], c) for c in cells
                         if c["camera"] == cam and c["method"] == m and c["snr_db"] == 20.0 and c["bits"])
            if not pts:
                continue
            xs = [x for x, _ in pts]
            ys = [max(c["ber"], 0.3 / c["bits"]) for _, c in pts]  # zero errors drawn below 1/bits
            line, = ax.semilogy(xs, ys, marker="o", ms=3, label=m)
            bad = [(x, y) for (x, c), y in zip(pts, ys) if c["false_packets"]]
            if bad:
                ax.scatter(*zip(*bad), marker="x", s=40, color=line.get_color())
        ax.axhline(FEC_LIMIT, color="k", lw=0.8, ls="--")
        ax.axhline(1e-3, color="k", lw=0.6, ls=":")
        ts = next((c["row_period_us"] for c in cells if c["camera"] == cam), 0)
        ax.set_title(f"{cam} (Ts {ts:.3f} us), 20 dB")
        ax.set_xlabel("exposure (us)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("BER (0 errors drawn at 0.3 / bits; x: wrong packets)")
    axes[0][-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "ber_vs_exposure.png", dpi=110)
    plt.close(fig)
    return "ber_vs_exposure.png"


def write_report(out: Path, cells: list[dict], table: dict) -> Path:
    cameras = sorted({c["camera"] for c in cells}, key=lambda n: -next(c["row_period_us"] for c in cells
                                                                        if c["camera"] == n))
    order = ["none", "cae", "mlse", "auto"]
    methods = sorted({c["method"] for c in cells}, key=lambda m: (order.index(m) if m in order else 9, m))
    by = {(c["camera"], c["exposure_us"], c["snr_db"], c["method"]): c for c in cells}
    card = table["card"]
    n_auto = sum(c["method"] == "auto" for c in cells)
    L = ["# occ-rx validate: BER over exposure x row period x SNR\n",
         f"{card['how']}\n",
         f"- command: `{card['command']}`; commit {card['commit']}; {card['date']}",
         f"- machine: {card['machine']}",
         f"- cells: {card['cells']}, at least {card['min_bits_per_cell']:,} data bits each "
         f"(target {card['bits_per_cell_target']:,})"
         + (f"; and {n_auto:,} cells of `auto` itself, which check the table" if n_auto else "")]
    runs = Counter((c.get("cpu") or "earlier runs, not recorded per cell", c.get("date") or "") for c in cells)
    several = len(runs) > 1
    if several:
        L.append("- the cells come from several runs: " + "; ".join(
            f"{cpu}{', ' + day if day else ''}: {n:,} cell{'s' if n != 1 else ''}" for (cpu, day), n in sorted(runs.items(), key=lambda r: -r[1]))
                 + ". Their ms compare only within one run; the table's ms_per_frame, which `auto` orders by, "
                   "comes from one run (`--retime`; validation.json's card says which)")
    L.append("")
    pic = _plot(out, cells, cameras, methods)
    if pic:
        L.append(f"![BER against exposure at 20 dB]({pic})\n")

    L.append("## SNR at the FEC limit (3.8e-3) and ms per frame\n")
    L.append("SNR (camera domain, dB) at which each method's BER reaches the FEC limit, at the grid exposure "
             "nearest each reference ESR; `>30`: not reached by 30 dB; ms: mean decode time of a 1080 x 48 "
             "frame at that point (" + ("the machine of the cell's run, above" if several else "this machine") + ").\n")
    head = "| camera | ESR (exposure) | " + " | ".join(methods) + " |"
    L += [head, "|" + "---|" * (len(methods) + 2)]
    for cam in cameras:
        exps = sorted({c["exposure_us"] for c in cells if c["camera"] == cam})
        for esr in REFERENCE_ESR:
            if not exps:
                continue
            exp = min(exps, key=lambda e: abs(e / 94.5 - esr))
            row = [cam, f"{exp / 94.5:.2f} ({exp:g} us)"]
            for m in methods:
                cs = [c for (k_cam, k_exp, _, k_m), c in by.items() if k_cam == cam and k_exp == exp and k_m == m]
                if not cs:
                    row.append("-")
                    continue
                x = fec_crossing(cs)
                ms = sum(c["ms_per_frame"] for c in cs) / len(cs)
                if len(cs) == 1:  # one SNR measured: no crossing, only whether it passed there
                    s0 = cs[0]["snr_db"]
                    row.append(f"<= {s0:g} dB (only {s0:g} measured), {ms:.1f} ms" if x is not None
                               else f"> {s0:g} dB (only {s0:g} measured), {ms:.1f} ms")
                    continue
                row.append(f"{x:.1f} dB, {ms:.1f} ms" if x is not None else f">30 dB, {ms:.1f} ms")
            L.append("| " + " | ".join(row) + " |")
    L.append("")

    L.append("## Where each method holds at 20 dB (BER <= 1e-3, no wrong packet)\n")
    L.append("| method | " + " | ".join(cameras) + " | all |")
    L.append("|" + "---|" * (len(cameras) + 2))
    for m in methods:
        row, tot, ok_all = [m], 0, 0
        for cam in cameras:
            cs = [c for (k_cam, _, s, k_m), c in by.items() if k_cam == cam and k_m == m and s == 20.0]
            ok = sum(c["bits"] > 0 and c["ber"] <= 1e-3 and c["false_packets"] == 0 for c in cs)
            row.append(f"{ok} / {len(cs)}")
            tot += len(cs)
            ok_all += ok
        row.append(f"{ok_all} / {tot}")
        L.append("| " + " | ".join(row) + " |")
    chosen = [c for c in cells if c["method"] == "auto" and c["snr_db"] == 20.0]
    if chosen:
        counts: dict[str, int] = {}
        for c in chosen:
            for name in c.get("chosen") or ["?"]:
                counts[name] = counts.get(name, 0) + 1
        L.append("")
        L.append("`auto` at 20 dB chose: " + ", ".join(f"{k} at {v} of {len(chosen)} points"
                                                      for k, v in sorted(counts.items())))
    L.append("")

    L.append("## BER at 20 dB, every point\n")
    for cam in cameras:
        exps = sorted({c["exposure_us"] for c in cells if c["camera"] == cam})
        ts = next(c["row_period_us"] for c in cells if c["camera"] == cam)
        L.append(f"**{cam}** (Ts {ts:.4f} us, {94.5 / ts:.2f} rows per chip)\n")
        L.append("| exposure (us) | ESR | " + " | ".join(methods) + " |")
        L.append("|" + "---|" * (len(methods) + 2))
        for exp in exps:
            L.append(f"| {exp:g} | {exp / 94.5:.2f} | " + " | ".join(_ber(by.get((cam, exp, 20.0, m)))
                                                                   for m in methods) + " |")
        L.append("")
    path = out / "README.md"
    path.write_text("\n".join(L) + "\n")
    return path
