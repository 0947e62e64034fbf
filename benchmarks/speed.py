"""Issue 8's measurement: per-frame cost against the paper's configuration, and BER on reference scenes.

    .venv/bin/python benchmarks/speed.py [--frames 300] [--ber-frames 150] [--variants ...] [--json FILE]

Speed: ``receiver.tools.bench`` (what ``occ-rx bench`` runs): simulated 1920x1080 sRGB
frames at 444 us, 20 dB, decoded by ``FrameDecoder`` with every variant and with
the paper's configuration (cae2, float, over six 256x16 windows per frame, then the
same sync and decoding), the rows taking turns of 20 frames so that every ratio
compares two figures taken under the same load.  One onnxruntime thread.

Accuracy: the reference scenes of docs/speed.md (occ-sim, lit rows 0.03..0.97,
64 columns, sRGB 8-bit, seed 21), each decoded by every variant and scored with
``receiver.tools.scoring.score_packets`` (docs/spec.md: a missed packet counts half
its data bits); bit counts are printed beside every BER.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from receiver.tools.bench import PAPER_WINDOWS, format_table, platform_line, run_bench, synth_frames
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.scoring import Score, score_packets
from receiver.tools.simulate import SimConfig, Simulator, simulate_frames

REFERENCE_SCENES = ((444.0, 10.0), (444.0, 15.0), (633.0, 15.0), (161.0, 10.0), (312.0, 12.0), (520.0, 15.0))
VARIANTS = ("cae2", "cae1d", "cae1d-int8", "cae1d-lite", "cae1d-lite-int8", "none", "mlse")
BER_VARIANTS = ("paper",) + VARIANTS  # "paper": cae2 over six windows per frame, as the speed reference


def scene_ber(exposure_us: float, snr_db: float, variants: list[str], frames: int) -> dict[str, Score]:
    """Every variant over the same simulated frames of one reference scene."""
    cfg = SimConfig(link=LinkParams(exposure_us=exposure_us), snr_db=snr_db, seed=21,
                    source_rows=(0.03, 0.97)).keep_columns(64)
    decoders = {v: (FrameDecoder(cfg.scene(), equalizer="cae2", equalizer_options={"windows": PAPER_WINDOWS})
                    if v == "paper" else FrameDecoder(cfg.scene(), equalizer=v)) for v in variants}
    scores = {v: Score() for v in variants}
    # a correct packet at the lit edge that the truth does not list is an extra, not a false, packet
    sent = {"".join(map(str, p)) for p in Simulator(cfg).payloads}
    for frame, truth in simulate_frames(cfg, frames):
        for v, dec in decoders.items():
            got = [{"frame": p.frame, "row": p.row, "row_exact": p.row_exact, "data_bits": p.data_bits}
                   for p in dec.decode(frame).packets]
            scores[v] = scores[v] + score_packets(truth, got, payloads=sent)
    return scores


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300, help="timed frames per variant (default 300)")
    ap.add_argument("--ber-frames", type=int, default=150, help="frames per reference scene (0: skip)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), help="timed variants")
    ap.add_argument("--ber-variants", nargs="+", default=list(BER_VARIANTS), help="variants scored on the scenes")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    a = ap.parse_args(argv)
    say = lambda m: print(f"speed.py: {m}", file=sys.stderr, flush=True)  # noqa: E731
    out: dict = {"machine": platform_line()}
    scene, frames = synth_frames(444.0, 20.0, 12)
    results, paper_ms = run_bench(scene, frames, a.variants, [1], a.frames, progress=say) if a.frames else ([], {})
    print(f"# machine: {out['machine']}")
    print(f"## speed: 12 simulated 1920x1080 frames, 444 us, 20 dB; {a.frames} frames per row, rows in turns of 20 frames\n")
    print(format_table(results, paper_ms))
    out["speed"] = [r.to_dict(paper_ms.get(r.threads)) for r in results]
    if a.ber_frames:
        print(f"\n## BER on the reference scenes ({a.ber_frames} frames each, errors / data bits, missed and false packets)\n")
        print("| scene | " + " | ".join(a.ber_variants) + " |")
        print("|---|" + "---|" * len(a.ber_variants))
        out["ber"] = []
        for e, s in REFERENCE_SCENES:
            scores = scene_ber(e, s, a.ber_variants, a.ber_frames)
            cells = [f"{sc.errors:g} / {sc.bits} ({sc.missed} missed, {sc.false_packets} false)" for sc in scores.values()]
            print(f"| {e:g} us, {s:g} dB | " + " | ".join(cells) + " |", flush=True)
            out["ber"].append({"exposure_us": e, "snr_db": s, "frames": a.ber_frames,
                               **{v: {"errors": sc.errors, "bits": sc.bits, "missed": sc.missed, "false_packets": sc.false_packets, "ber": sc.ber}
                                  for v, sc in scores.items()}})
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
