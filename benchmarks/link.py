"""The link with its message layer, measured on occ-sim from occ-tx waveforms (docs/link.md).

    nice -n 10 .venv/bin/python benchmarks/link.py [--frames 300] [--out build/link] [--quick]

1. goodput: delivered message bits per second against SNR (0-30 dB) and source height (50, 75,
   90 %), each height with the profile fitted to it, beside the raw limit rows x fps / 2 / rows a chip;
2. packet lengths: the fitted profile against its neighbours at 90 % / 20 dB (computed, then measured);
3. faster chips: 5 down to 1.5 rows a chip at 20 dB (exposure 444 us), profiles re-fitted, cae1d-lite-int8 and mlse;
4. integrity: wrong packets measured at 0-10 dB, then >= 10,000 messages through the receiver
   with those error patterns injected, wrong messages counted;
5. the raw-packet baseline (no message layer, duplicates counted), 18- and 42-bit packets.

The transmitter is occ-tx's RP2040 target (its fractional-divider clock), sending a stream of
distinct 48-byte messages once (no repetition).  Each point is cached in OUT/cache.json.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from receiver.messages.codec import MessageReceiver, encode_messages, parse_packet
from receiver.messages.profile import Profile, fit_profile, get_profile, model
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, Simulator, WaveformSimulator
from receiver.tx import targets
from receiver.tx.waveform import chips_for

MESSAGE_BYTES = 48
EQUALIZER = "cae1d-lite-int8"  # the CAE trained for the paper's scene (444 us, 5 rows a chip)
ROWS = 1080
FPS = 30.0


def raw_limit(link: LinkParams) -> float:
    return ROWS * FPS / 2 / link.rows_per_chip


def whole_packet_ceiling(lit_rows: float, link: LinkParams | None = None) -> float:
    """Data bits a second that whole packets can carry, over every SPEC packet length, with no
    message overhead at all: max over D of (lit rows / rows a packet - 1) * D * fps."""
    link = link or LinkParams()
    return max(max(0.0, lit_rows / (Framing(data_bits=d).chips * link.rows_per_chip) - 1) * d * FPS
               for d in range(3, 90, 3))


def scene(height: float, snr: float, framing: Framing, link: LinkParams, seed: int) -> SimConfig:
    top = (1.0 - height) / 2
    return SimConfig(link=link, framing=framing, snr_db=snr, source_rows=(top, 1.0 - top), seed=seed,
                     tx_phase_us=0.0).keep_columns(48)


def run_point(profile: Profile, height: float, snr: float, link: LinkParams, n_frames: int, seed: int,
              equalizer: str = EQUALIZER) -> dict:
    rnd = random.Random(seed)
    pkt_us = profile.packet_us(link)
    n_blocks = math.ceil(n_frames / FPS * 1e6 / profile.block_us(link)) + 2
    n_msgs = max(1, n_blocks * profile.block_data_bytes // (MESSAGE_BYTES + 7) + 1)
    msgs = [rnd.randbytes(MESSAGE_BYTES) for _ in range(n_msgs)]
    sent = encode_messages(msgs, profile)
    chips, starts = chips_for(sent, profile.framing)
    plan = targets.plan_rp2040(link.symbol_us)
    wave = targets.waveform(plan, chips, [(s * plan.actual_chip_us, b) for s, b in starts],
                            profile.framing.chips * plan.actual_chip_us)
    cfg = scene(height, snr, profile.framing, link, seed)
    sim = WaveformSimulator(cfg, wave)
    dec = FrameDecoder(replace(cfg.scene(), framing=profile.framing), equalizer=equalizer)
    rx = MessageReceiver(profile)
    sent_set = set(msgs)
    t_cpu = time.process_time()
    n_truth = n_dec = n_wrong = n_wrong_pass = 0
    patterns: list[str] = []
    delivered = wrong_msgs = 0
    for k in range(n_frames):
        fr = sim.render(k)
        n_truth += len(sim.truth_packets(k))
        for p in dec.decode(fr).packets:
            n_dec += 1
            t_us = k * 1e6 / FPS + (p.row_exact if p.row_exact is not None else p.row) * link.row_period_us
            i = int(round(t_us / (pkt_us * plan.actual_chip_us / link.symbol_us)))
            truth = sent[i] if 0 <= i < len(sent) else None
            if p.data_bits != truth:
                n_wrong += 1
                if parse_packet(p.data_bits, profile) is not None:
                    n_wrong_pass += 1
                if truth is not None:
                    patterns.append("".join("1" if a != b else "0" for a, b in zip(p.data_bits, truth)))
            for m in rx.push(p):
                if m.data in sent_set:
                    delivered += 1
                else:
                    wrong_msgs += 1
    secs = n_frames / FPS
    m = model(profile, height * ROWS, FPS, link)
    return {"profile": profile.to_dict(), "height": height, "snr_db": snr, "chip_us": link.symbol_us,
            "rows_per_chip": link.rows_per_chip, "equalizer": equalizer, "frames": n_frames,
            "truth_packets": n_truth, "decoded_packets": n_dec, "wrong_packets": n_wrong,
            "wrong_packets_passing_crc": n_wrong_pass, "error_patterns": patterns[:200],
            "messages_delivered": delivered, "wrong_messages": wrong_msgs,
            "goodput_bps": delivered * MESSAGE_BYTES * 8 / secs, "raw_limit_bps": raw_limit(link),
            "model_stream_goodput_bps": m["stream_goodput_bps"], "model_seen": m["seen"],
            "blocks": rx.stats.blocks, "failed_decodes": rx.stats.failed_decodes,
            "bad_records": rx.stats.bad_records, "cpu_s": time.process_time() - t_cpu}


def run_raw(data_bits: int, height: float, snr: float, n_frames: int, seed: int) -> dict:
    """Today's raw packets: 8 random payloads cycled, every decoded packet counted (duplicates too)."""
    cfg = scene(height, snr, Framing(data_bits=data_bits), LinkParams(), seed)
    sim = Simulator(cfg)
    dec = FrameDecoder(cfg.scene(), equalizer=EQUALIZER)
    n = sum(len(dec.decode(sim.render(k)).packets) for k in range(n_frames))
    return {"data_bits": data_bits, "height": height, "snr_db": snr, "frames": n_frames, "decoded": n,
            "bps": n * data_bits / (n_frames / FPS), "raw_limit_bps": raw_limit(LinkParams())}


def integrity_monte_carlo(patterns: list[str], wrong_rate: float, n_messages: int, seed: int = 0) -> dict:
    """``n_messages`` 20-byte messages (one h90 block each) through the receiver: each packet lands
    with the measured probability, and a landed packet is replaced by a wrong one with probability
    ``wrong_rate``, its errors one of the ``patterns`` measured on simulated frames (XOR with the
    sent packet), so wrong packets carry plausible seq and index fields."""
    prof = get_profile("h90")
    rng = np.random.default_rng(seed)
    rnd = random.Random(seed)
    msgs = [rnd.randbytes(20) for _ in range(n_messages)]
    sent = encode_messages(msgs, prof)
    sent_set = set(msgs)
    rx = MessageReceiver(prof)
    seen = model(prof, 0.9 * ROWS)["seen"]
    pkt_ns = int(prof.packet_us() * 1e3)
    pats = [np.frombuffer(p.encode(), np.uint8) - 48 for p in patterns if len(p) == prof.data_bits] or None
    delivered = wrong = injected = 0

    class P:  # a decoded packet as the receiver sees it
        __slots__ = ("data_bits", "frame", "timestamp_ns")

    for i, bits in enumerate(sent):
        if rng.random() >= seen:
            continue
        if rng.random() < wrong_rate:
            injected += 1
            b = np.frombuffer(bits.encode(), np.uint8) - 48
            e = pats[rng.integers(len(pats))] if pats else (rng.random(b.size) < 2 / b.size).astype(np.uint8)
            bits = "".join("1" if v else "0" for v in (b ^ e))
        p = P()
        p.data_bits, p.frame, p.timestamp_ns = bits, i, i * pkt_ns
        for m in rx.push(p):
            if m.data in sent_set:
                delivered += 1
            else:
                wrong += 1
    return {"messages_sent": n_messages, "messages_delivered": delivered, "wrong_messages": wrong,
            "wrong_packets_injected": injected, "wrong_rate": wrong_rate, "patterns": len(patterns),
            "bad_records": rx.stats.bad_records, "failed_decodes": rx.stats.failed_decodes,
            "bad_packets": rx.stats.bad_packets}


class Cache:
    def __init__(self, path: Path):
        self.path = path
        self.data = json.loads(path.read_text()) if path.exists() else {}

    def get(self, key: str, fn):
        if key not in self.data:
            t = time.monotonic()
            self.data[key] = fn()
            self.data[key]["wall_s"] = time.monotonic() - t
            self.path.write_text(json.dumps(self.data, indent=0))
            print(f"  {key}: {time.monotonic() - t:.0f} s", flush=True)
        return self.data[key]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--out", default="build/link")
    ap.add_argument("--quick", action="store_true", help="20 dB only, 120 frames (a smoke run)")
    ap.add_argument("--messages", type=int, default=11000, help="integrity Monte-Carlo messages")
    ap.add_argument("--fast-general", action="store_true",
                    help="only section 3b: faster chips with the exposure scaled to keep the ESR (--esr), "
                         "for the scene-general CAE (cae), auto and mlse")
    ap.add_argument("--esr", type=float, default=4.7, help="the ESR section 3b keeps (default %(default)s)")
    a = ap.parse_args()
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Cache(out / "cache.json")
    nf = 120 if a.quick else a.frames
    if a.fast_general:
        return fast_general(cache, nf, a.esr, out)
    snrs = [20.0] if a.quick else [0.0, 5.0, 10.0, 15.0, 20.0, 25.0, 30.0]
    heights = [0.5, 0.75, 0.9]
    base = LinkParams()
    res: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}",
                 "frames": nf, "message_bytes": MESSAGE_BYTES}
    # 1. goodput grid
    grid = []
    for h in heights:
        prof, _ = fit_profile(h * ROWS, FPS, base)
        for s in snrs:
            grid.append(cache.get(f"grid {prof.name} h{h} snr{s} f{nf}", lambda: run_point(prof, h, s, base, nf, seed=11)))
    res["grid"] = grid
    # 2. packet lengths at 90 % / 20 dB
    lengths = []
    for d, r in ((18, 2), (27, 3), (36, 4)):
        probe = Profile("p", data_bits=d, seq_bits=2, index_bits=6, crc_bits=r, k=2, n=64)
        seen = model(probe, 0.9 * ROWS)["seen"]
        for margin in (1.1, 1.25, 1.5):
            k = int(64 * seen / margin)
            prof = Profile(f"d{d}-k{k}", data_bits=d, seq_bits=2, index_bits=6, crc_bits=r, k=k, n=64)
            lengths.append(cache.get(f"len {prof.name} f{nf}", lambda: run_point(prof, 0.9, 20.0, base, nf, seed=12)))
    res["lengths"] = lengths
    # 3. faster chips
    fast = []
    for rpc in (5, 4, 3, 2, 1.5):
        link = LinkParams(symbol_us=round(base.row_period_us * rpc, 3))
        prof, _ = fit_profile(0.9 * ROWS, FPS, link)
        for eq in (EQUALIZER, "mlse"):
            n = nf if eq == EQUALIZER else min(nf, 150)  # MLSE costs 0.15-0.35 s a frame here
            fast.append(cache.get(f"fast {prof.name} rpc{rpc} {eq} f{n}",
                                  lambda: run_point(prof, 0.9, 20.0, link, n, seed=13, equalizer=eq)))
    res["fast"] = fast
    # 4. integrity
    low = [g for g in grid if g["snr_db"] <= 10.0]
    pats = [p for g in low for p in g["error_patterns"] if len(p) == get_profile("h90").data_bits]
    dec = sum(g["decoded_packets"] for g in low)
    wrong = sum(g["wrong_packets"] for g in low)
    measured = wrong / dec if dec else 0.0
    rate = max(measured, 0.02)
    res["integrity"] = {"decoded_packets_0_10dB": dec, "wrong_packets_0_10dB": wrong,
                        "wrong_passing_crc_0_10dB": sum(g["wrong_packets_passing_crc"] for g in low),
                        "measured_wrong_rate": measured,
                        **cache.get(f"integrity n{a.messages} rate{rate:.5f} p{len(pats)}",
                                    lambda: integrity_monte_carlo(pats, rate, a.messages))}
    # 5. raw-packet baseline
    res["raw"] = [cache.get(f"raw d{d} h{h} f{nf}", lambda: run_raw(d, h, 20.0, nf, seed=14))
                  for d in (18, 42) for h in heights]
    (out / "link.json").write_text(json.dumps(res, indent=1))
    plot(res, out / "goodput.png")
    print_tables(res)
    return 0


def fast_general(cache: "Cache", nf: int, esr: float, out: Path) -> int:
    """3b. Faster chips as a user would run them: the exposure shortened with the chip (same ESR), so the
    scene-general CAE, which resamples to 5 rows a chip, stays in its band; 20 dB, source over 90 %."""
    base = LinkParams()
    rows = []
    for rpc in (5, 4, 3, 2.5, 2):
        chip = round(base.row_period_us * rpc, 3)
        link = LinkParams(symbol_us=chip, exposure_us=round(esr * chip, 1))
        prof, _ = fit_profile(0.9 * ROWS, FPS, link)
        for eq in ("cae", "auto", "mlse"):
            n = nf if eq != "mlse" else min(nf, 150)
            rows.append(cache.get(f"fastgen {prof.name} rpc{rpc} esr{esr:g} {eq} f{n}",
                                  lambda: run_point(prof, 0.9, 20.0, link, n, seed=15, equalizer=eq)))
    res = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}", "esr": esr,
           "frames": nf, "message_bytes": MESSAGE_BYTES, "fast_general": rows}
    (out / "fast_general.json").write_text(json.dumps(res, indent=1))
    print(f"\nmachine: {res['machine']}; ESR {esr:g} kept (exposure = ESR x chip); 20 dB, source over 90 %")
    print("\n| rows a chip | chip us | exposure us | equalizer | profile | decoded | wrong | msgs | wrong msgs | "
          "goodput bit/s | % of paper raw limit | CPU ms/frame |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    paper = raw_limit(base)
    for g in rows:
        print(f"| {g['rows_per_chip']:.2f} | {g['chip_us']:g} | {round(esr * g['chip_us'], 1):g} | {g['equalizer']} | "
              f"{g['profile']['name']} | {g['decoded_packets']} | {g['wrong_packets']} | {g['messages_delivered']} | "
              f"{g['wrong_messages']} | {g['goodput_bps']:.0f} | {g['goodput_bps'] / paper:.1%} | "
              f"{1e3 * g['cpu_s'] / g['frames']:.0f} |")
    return 0


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.2))
    for h, mk in ((0.5, "o"), (0.75, "s"), (0.9, "^")):
        pts = sorted((g["snr_db"], g["goodput_bps"]) for g in res["grid"] if g["height"] == h)
        name = next(g["profile"]["name"] for g in res["grid"] if g["height"] == h)
        ax.plot(*zip(*pts), marker=mk, label=f"source over {h:.0%} ({name})")
    raw = res["grid"][0]["raw_limit_bps"]
    ax.axhline(raw, color="k", ls="--", lw=1, label=f"raw limit {raw:.0f} bit/s (rows x fps / 2 / rows a chip)")
    ax.axhline(0.4 * raw, color="gray", ls=":", lw=1, label="40 % of the raw limit")
    ceiling = whole_packet_ceiling(0.9 * ROWS)
    ax.axhline(ceiling, color="tab:green", ls="-.", lw=1,
               label=f"whole packets, 90 %, no overhead: {ceiling:.0f} bit/s (computed)")
    ax.set_xlabel("camera-domain SNR (dB)")
    ax.set_ylabel("delivered message bits / s")
    ax.set_title("occ-tx -> occ-sim -> occ-rx, chip 94.5 us, 444 us exposure, 30 fps")
    ax.set_ylim(0, raw * 1.05)
    ax.legend(fontsize=8, loc="center right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def print_tables(res: dict) -> None:
    print(f"\nmachine: {res['machine']}; {res['frames']} frames a point; {res['message_bytes']}-byte messages")
    print("\n| height | profile | SNR dB | truth pkts | decoded | wrong | msgs | wrong msgs | goodput bit/s | % raw | computed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for g in res["grid"]:
        print(f"| {g['height']:.0%} | {g['profile']['name']} | {g['snr_db']:g} | {g['truth_packets']} | {g['decoded_packets']} | "
              f"{g['wrong_packets']} | {g['messages_delivered']} | {g['wrong_messages']} | {g['goodput_bps']:.0f} | "
              f"{g['goodput_bps'] / g['raw_limit_bps']:.1%} | {g['model_stream_goodput_bps']:.0f} |")
    print("\n| profile | data bits | k of n | goodput bit/s | computed |")
    print("|---|---|---|---|---|")
    for g in res["lengths"]:
        p = g["profile"]
        print(f"| {p['name']} | {p['data_bits']} | {p['k']} of {p['n']} | {g['goodput_bps']:.0f} | {g['model_stream_goodput_bps']:.0f} |")
    print("\n| rows a chip | chip us | equalizer | profile | decoded | wrong | msgs | wrong msgs | goodput bit/s | raw limit |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for g in res["fast"]:
        print(f"| {g['rows_per_chip']:.2f} | {g['chip_us']:g} | {g['equalizer']} | {g['profile']['name']} | {g['decoded_packets']} | "
              f"{g['wrong_packets']} | {g['messages_delivered']} | {g['wrong_messages']} | {g['goodput_bps']:.0f} | {g['raw_limit_bps']:.0f} |")
    print("\nintegrity:", json.dumps(res["integrity"]))
    print("\n| raw packets | height | decoded | bit/s (duplicates counted) | % raw |")
    print("|---|---|---|---|---|")
    for r in res["raw"]:
        print(f"| {r['data_bits']} bits | {r['height']:.0%} | {r['decoded']} | {r['bps']:.0f} | {r['bps'] / r['raw_limit_bps']:.1%} |")


if __name__ == "__main__":
    raise SystemExit(main())
