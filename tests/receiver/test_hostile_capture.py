"""A hostile or broken capture directory (issue 16, item 3): symlinks to /dev/zero and out of the
directory, FIFOs, a PNG decompression bomb, an NPY header claiming 9 TiB, a frame whose decoding
runs out of memory.  Each is one skipped, counted frame with a one-line reason; the good frames
are all decoded; nothing blocks, nothing grows memory.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from daemon_support import LogLines, SlowDecoder, tiny_capture
from receiver.io import capture as capture_mod
from receiver.io.capture import CaptureError, open_capture
from receiver.service.config import resolve
from receiver.service.daemon import EXIT_OK, Daemon

N = 12


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def png_bomb(path: Path, side: int = 30000) -> None:
    """A real, valid 1-bit PNG of side x side zero pixels: about 110 kB that decode to 900 MB."""
    row = b"\0" * (1 + (side + 7) // 8)
    comp = zlib.compressobj(9)
    body = b"".join(comp.compress(row) for _ in range(side)) + comp.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", body)
                     + _png_chunk(b"IEND", b""))


def npy_claiming(path: Path, shape: tuple, dtype: str = "|u1") -> None:
    header = repr({"descr": dtype, "fortran_order": False, "shape": shape}).encode()
    header += b" " * (63 - (10 + len(header)) % 64) + b"\n"
    path.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header + b"\0" * 4096)


@pytest.fixture
def hostile(tmp_path):
    """A 12-frame capture; frames 2-8 replaced by hostile entries."""
    d = tiny_capture(tmp_path / "cap", N, fps=30.0)
    outside = tmp_path / "outside.npy"
    np.save(outside, np.full((6, 8), 99, np.uint8))  # a valid frame, but not in the directory
    meta = json.loads((d / "capture.json").read_text())
    names = meta["frames"]
    for i in range(2, 9):
        (d / names[i]).unlink()
    os.symlink("/dev/zero", d / names[2])
    os.symlink(outside, d / names[3])
    os.mkfifo(d / names[4])
    npy_claiming(d / names[5], (3_000_000, 3_000_000))  # 9 TiB of uint8
    names[6] = "frame_000006.png"
    png_bomb(d / names[6])
    os.symlink("frame_000007.npy", d / names[7])  # a symlink loop onto itself
    names[8] = "frame_000008.png"
    png_bomb(d / names[8], side=8000)  # small enough a file (8 kB); its IHDR gives it away
    (d / "capture.json").write_text(json.dumps(meta))
    return d


REASONS = {
    2: "resolves to /dev/zero, outside the capture directory",
    3: "outside.npy, outside the capture directory",
    4: "not a regular file (a FIFO, device or directory is never read)",
    5: "wrong size 3000000x3000000: capture.json says width=8, height=6",
    6: "109445 bytes, more than the 66169 a file of this capture may hold",  # 110 kB for 8x6 pixels
    7: "cannot resolve the path",
    8: "wrong size 8000x8000: capture.json says width=8, height=6",
}


def test_each_hostile_entry_is_refused_before_it_is_read(hostile):
    cap = open_capture(hostile)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for i in range(N):
        if i in REASONS:
            with pytest.raises(CaptureError) as e:
                cap.read_frame(i)
            assert REASONS[i] in str(e.value) and "\n" not in str(e.value)
        else:
            assert int(cap.read_frame(i).image[0, 0]) == i
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 50  # the bomb and the 9 TiB header were never decoded (they took GBs before)


def test_replay_of_a_hostile_directory_skips_and_counts(hostile):
    dec = SlowDecoder()
    s = resolve({"replay": str(hostile), "stats_interval": 0.0, "stdout": False})
    d = Daemon(s, decoder_factory=lambda scene, st: dec, sinks=[])
    with LogLines() as log:
        assert d.run() == EXIT_OK
    c = d.stats.snapshot()["counts"]
    assert dec.seen == [i for i in range(N) if i not in REASONS]
    assert c["frames_bad"] == len(REASONS) and c["frames_in"] == c["frames_decoded"] == N - len(REASONS)
    assert sum(log.count(REASONS[i]) for i in REASONS) == len(REASONS)


def test_out_of_memory_while_decoding_is_a_skipped_frame(tmp_path, monkeypatch):
    """Fault injection: the PNG decoder raises MemoryError on frame 1 only."""
    d = tmp_path / "cap"
    from receiver.io.capture import CaptureWriter
    from receiver.types import Frame, SceneInfo

    with CaptureWriter(d, SceneInfo(width=8, height=6, channel="gray"), fmt="png") as w:
        for i in range(3):
            w.write(Frame(image=np.full((6, 8), i, np.uint8), index=i, timestamp_ns=i))
    real = capture_mod.cv2.imdecode
    calls = []

    def imdecode(buf, flags):
        calls.append(1)
        if len(calls) == 2:
            raise MemoryError()
        return real(buf, flags)

    monkeypatch.setattr(capture_mod.cv2, "imdecode", imdecode)
    dec = SlowDecoder()
    daemon = Daemon(resolve({"replay": str(d), "stats_interval": 0.0, "stdout": False}),
                    decoder_factory=lambda scene, st: dec, sinks=[])
    assert daemon.run() == EXIT_OK
    assert dec.seen == [0, 2] and daemon.stats["frames_bad"] == 1


def test_occ_rx_on_a_hostile_directory_ends_and_answers_sigterm(hostile, tmp_path):
    """The real command: it never blocks on the FIFO; replayed paced, SIGTERM ends it at once with 0."""
    cmd = [sys.executable, "-m", "receiver.service.cli", "--replay", str(hostile), "--equalizer", "none"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"{len(REASONS)} bad frames skipped" in r.stderr and "Traceback" not in r.stderr
    meta = json.loads((hostile / "capture.json").read_text())
    meta["fps"], meta["timestamps_ns"] = 2.0, [i * 500_000_000 for i in range(N)]  # paced: 6 s long
    (hostile / "capture.json").write_text(json.dumps(meta))
    p = subprocess.Popen(cmd + ["--pace"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen = []
    for line in p.stderr:  # wait until it replays (the start can take seconds on a loaded machine)
        seen.append(line)
        if "receiving from replay" in line:
            break
    time.sleep(0.5)
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, "".join(seen) + err
    assert "frames:" in err  # the summary: it finished properly
