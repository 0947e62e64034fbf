"""Helpers shared by the daemon's tests: a small simulated capture and a pty null modem."""

from __future__ import annotations

import json
import os
import select
import threading
import time
from pathlib import Path

from receiver.phy.framing import Framing
from receiver.tools.simulate import SimConfig, write_capture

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
