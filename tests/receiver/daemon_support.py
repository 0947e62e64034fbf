"""Helpers shared by the daemon's tests: a small simulated capture, a pty null modem, a decoder
stand-in for plumbing tests, a replay camera with injected faults and a log recorder."""

from __future__ import annotations

import json
import os
import select
import threading
import time
from pathlib import Path

import logging

import numpy as np

from receiver.io.cameras.base import CameraError
from receiver.io.cameras.replay import ReplayCamera
from receiver.io.capture import CaptureWriter
from receiver.phy.framing import Framing
from receiver.pipeline import FrameResult
from receiver.tools.simulate import SimConfig, write_capture
from receiver.types import Frame, Packet, SceneInfo

# 4 frames of 48 x 1080 at 25 dB with short (12-data-bit) packets: 16 packets in the truth,
# about 1 s to decode with the CAE on a 2-core machine.
SMALL_CAPTURE = dict(snr_db=25.0, seed=3, source_rows=(0.02, 0.98), framing=Framing(data_bits=12))


def make_capture(directory: Path, n_frames: int = 4, **overrides) -> Path:
    cfg = SimConfig(**{**SMALL_CAPTURE, **overrides}).keep_columns(48)
    return write_capture(cfg, n_frames, directory)


def truth_bits(directory: Path) -> list[tuple[int, str]]:
    t = json.loads((Path(directory) / "truth.json").read_text())
    return [(p["frame"], p["data_bits"]) for p in t["packets"]]


class NullModem:
    """Two pty pairs joined by a relay thread, like ``socat pty pty``: what is written to
    ``port_a`` (the daemon's side, a symlink to pty A's slave) comes out of ``port_b``
    (the consumer's side, pty B's slave).  :meth:`unplug` makes port A vanish as an
    unplugged USB adapter does; :meth:`replug` brings it back as a new device.
    """

    def __init__(self, directory: Path) -> None:
        self.link = Path(directory) / "ttyOCC0"
        self.b_master, self.b_slave = os.openpty()
        self.port_b = os.ttyname(self.b_slave)
        self._lock = threading.Lock()
        self.a_master = self.a_slave = None
        self.replug()
        self._stop = False
        self._thread = threading.Thread(target=self._relay, daemon=True)
        self._thread.start()

    @property
    def port_a(self) -> str:
        return str(self.link)

    def replug(self) -> None:
        with self._lock:
            self.a_master, self.a_slave = os.openpty()
            tmp = self.link.with_suffix(".new")
            os.symlink(os.ttyname(self.a_slave), tmp)
            os.replace(tmp, self.link)

    def unplug(self) -> None:
        with self._lock:
            self.link.unlink()
            os.close(self.a_master)
            os.close(self.a_slave)
            self.a_master = self.a_slave = None

    def _relay(self) -> None:
        while not self._stop:
            # select and read under the lock, so that unplug() never closes the master while a
            # select() here still holds it open (the kernel would then accept writes to a "gone" port)
            with self._lock:
                fd = self.a_master
                try:
                    r = select.select([fd], [], [], 0.02)[0] if fd is not None else []
                    if r:
                        os.write(self.b_master, os.read(fd, 65536))
                except OSError:
                    r = []
            if not r:
                time.sleep(0.005)

    def close(self) -> None:
        self._stop = True
        self._thread.join(1.0)
        if self.a_master is not None:
            self.unplug()
        os.close(self.b_master)
        os.close(self.b_slave)


def read_exactly(port, n: int, timeout: float = 15.0) -> bytes:
    """Read ``n`` bytes from a pyserial port (fewer if the timeout passes)."""
    buf = bytearray()
    end = time.monotonic() + timeout
    while len(buf) < n and time.monotonic() < end:
        buf += port.read(n - len(buf))
    return bytes(buf)


class SlowDecoder:
    """A decoder STAND-IN for plumbing tests: takes ``delay`` seconds, one packet per frame.

    ``fail``: raise this exception on every frame instead; ``warnings(frame) -> list[str]``: the
    warnings each result carries.
    """

    def __init__(self, delay: float = 0.0, on_frame=None, fail: Exception | None = None, warnings=None):
        self.delay, self.on_frame, self.seen = delay, on_frame, []
        self.fail, self.warnings = fail, warnings

    def decode(self, frame: Frame) -> FrameResult:
        time.sleep(self.delay)
        self.seen.append(frame.index)
        if self.on_frame:
            self.on_frame(frame)
        if self.fail is not None:
            raise self.fail
        p = Packet(frame=frame.index, row=0, data_bits="1" * 8, data_hex="ff", timestamp_ns=frame.timestamp_ns)
        return FrameResult(packets=[p], candidates=2, rejected=1, timings_ms={"fake": 1.0},
                           warnings=list(self.warnings(frame)) if self.warnings else [])


def tiny_capture(directory: Path, n: int, fps: float, timestamps_ns=None) -> Path:
    """``n`` real 8x6 NPY frames (frame i is filled with i) and their capture.json."""
    scene = SceneInfo(width=8, height=6, channel="gray", fps=fps)
    with CaptureWriter(directory, scene, fmt="npy") as w:
        for i in range(n):
            ts = int(i * 1e9 / fps) if timestamps_ns is None else int(timestamps_ns[i])
            w.write(Frame(image=np.full((6, 8), i, np.uint8), index=i, timestamp_ns=ts))
    return directory


class FaultyReplay(ReplayCamera):
    """A real ReplayCamera with injected faults (fault injection, not a stand-in for the replay).

    ``faults``: shared dict (it outlives a camera, as a device outlives its driver object):
      * ``start_errors``: how many more start() calls raise ``OSError`` (camera missing);
      * ``read_errors``: {read number: exception} raised instead of that read (nothing consumed);
      * ``unplug``: {read number: k}: that read raises ``OSError`` and the next k starts fail too;
      * ``hang_at``: the read number that blocks until stop() (``hang_forever``: even then);
      * ``hang_start``: the start number (1 = the first) that blocks until stop(), then fails;
      * ``reads``: reads so far (counted here).
    """

    def __init__(self, directory, faults: dict, **kw) -> None:
        super().__init__(directory, **kw)
        self.faults = faults
        faults.setdefault("reads", 0)
        faults.setdefault("starts", 0)
        self._unblock = threading.Event()
        faults.setdefault("release", threading.Event())  # ends a hang_forever at the test's end

    def start(self) -> None:
        self.faults["starts"] += 1
        self._unblock.clear()
        if self.faults.get("hang_start") == self.faults["starts"]:
            self._unblock.wait()
            raise CameraError("start aborted by stop()")
        if self.faults.get("start_errors", 0) > 0:
            self.faults["start_errors"] -= 1
            raise OSError(19, "No such device")
        super().start()

    def read(self, timeout: float = 2.0) -> Frame:
        n = self.faults["reads"]
        self.faults["reads"] = n + 1
        err = self.faults.get("read_errors", {}).pop(n, None)
        if err is not None:
            raise err
        k = self.faults.get("unplug", {}).pop(n, None)
        if k is not None:
            self.faults["start_errors"] = k
            raise OSError(19, "No such device")
        if self.faults.get("hang_at") == n:
            self.faults["hang_at"] = None
            if self.faults.get("hang_forever"):
                self.faults["release"].wait()
            else:
                self._unblock.wait()
            raise CameraError("stream stopped while waiting for a frame")
        return super().read(timeout)

    def stop(self) -> None:
        self._unblock.set()
        super().stop()


class LogLines(logging.Handler):
    """Collects what the ``occ-rx`` loggers log (``with LogLines() as log: ...; log.lines``)."""

    def __init__(self, level: int = logging.INFO) -> None:
        super().__init__(level)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)

    @property
    def lines(self) -> list[str]:
        return [f"{r.levelname} {r.getMessage()}" for r in self.records]

    def count(self, text: str, level: str | None = None) -> int:
        """Lines holding ``text`` (the roll-up lines of held-back warnings left out)."""
        return sum(text in r.getMessage() and not r.getMessage().startswith("repeated warnings")
                   and (level is None or r.levelname == level) for r in self.records)

    def __enter__(self) -> "LogLines":
        self._logger = logging.getLogger("occ-rx")
        self._old_level = self._logger.level
        self._logger.setLevel(logging.INFO)
        self._logger.addHandler(self)
        return self

    def __exit__(self, *exc) -> None:
        self._logger.removeHandler(self)
        self._logger.setLevel(self._old_level)


class StalledReader:
    """A real pty whose reader stops reading for a while (a consumer that hangs), then drains it."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()  # the slave stays open here too, like a null modem's
        self.port = os.ttyname(self.slave)

    def drain(self, quiet: float = 1.0, timeout: float = 30.0) -> bytes:
        buf = bytearray()
        end = time.monotonic() + timeout
        last = time.monotonic()
        while time.monotonic() < end and time.monotonic() - last < quiet:
            if select.select([self.master], [], [], 0.05)[0]:
                buf += os.read(self.master, 65536)
                last = time.monotonic()
        return bytes(buf)

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)
