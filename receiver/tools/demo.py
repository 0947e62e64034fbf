"""``make demo``: simulate a capture, decode it with ``occ-rx --replay``, print the packets.

    python -m receiver.tools.demo [--out build/demo-capture] [--frames 30] [--snr-db 20] [--exposure-us 444]

It runs the real command line in a child process, exactly as a user would, then
compares what it printed with the simulator's ``truth.json``.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from receiver.io.capture import read_truth
from receiver.phy.link import LinkParams
from receiver.tools.scoring import packet_lines, score_packets
from receiver.tools.simulate import SimConfig, write_capture


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m receiver.tools.demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="build/demo-capture", help="capture directory to write (default: %(default)s)")
    p.add_argument("--frames", type=int, default=30, help="frames to simulate (default: %(default)s)")
    p.add_argument("--snr-db", type=float, default=20.0, help="camera-domain SNR (default: %(default)s)")
    p.add_argument("--exposure-us", type=float, default=444.0, help="exposure (default: %(default)s, ESR 4.7)")
    p.add_argument("--equalizer", default="auto", help="equalizer to decode with (default: %(default)s, as occ-rx)")
    a = p.parse_args(argv)

    out = Path(a.out)
    cfg = SimConfig(link=LinkParams(exposure_us=a.exposure_us), snr_db=a.snr_db, source_rows=(0.03, 0.97), seed=7)
    cfg = cfg.keep_columns(64)
    print(f"1/2 simulating {a.frames} frames into {out}/ (exposure {a.exposure_us:g} us, ESR "
          f"{cfg.link.esr:.2f}, {a.snr_db:g} dB, sRGB 8-bit, 64 columns of a 1920x1080 sensor)", file=sys.stderr)
    write_capture(cfg, a.frames, out)

    cmd = [sys.executable, "-m", "receiver.service.cli", "--replay", str(out), "--equalizer", a.equalizer]
    print(f"2/2 {' '.join(['occ-rx'] + cmd[3:])}", file=sys.stderr)
    run = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    sys.stdout.write(run.stdout)
    if run.returncode != 0:
        print(f"occ-rx failed with exit status {run.returncode}", file=sys.stderr)
        return run.returncode

    decoded = packet_lines(run.stdout)  # other classes of line (messages, stats) are skipped
    truth = (read_truth(out) or {}).get("packets", [])
    s = score_packets(truth, decoded)
    print(f"\n{len(decoded)} packets decoded; truth lists {s.packets} packets wholly inside the lit rows: "
          f"{s.decoded} decoded, {s.missed} missed, BER {s.describe()}; "
          f"{s.extra_packets} further correct packets at the source's edge, {s.false_packets} false.",
          file=sys.stderr)
    return 0 if s.false_packets == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
