"""systemd's ``sd_notify`` protocol in pure Python (no libsystemd).

The service manager passes ``NOTIFY_SOCKET`` (a filesystem path or an abstract name
starting with ``@``); the service sends newline-separated ``KEY=VALUE`` assignments as
one datagram.  ``WATCHDOG_USEC``/``WATCHDOG_PID`` tell how often ``WATCHDOG=1`` must
come.  Without ``NOTIFY_SOCKET`` every call is a no-op, so the daemon can always call it.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Mapping

log = logging.getLogger("occ-rx.sdnotify")


def under_systemd(env: Mapping[str, str] | None = None) -> bool:
    """True when this process was started by systemd (as a service or with systemd-run)."""
    env = os.environ if env is None else env
    return bool(env.get("NOTIFY_SOCKET") or env.get("INVOCATION_ID") or env.get("JOURNAL_STREAM"))


class Notifier:
    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.address = env.get("NOTIFY_SOCKET") or None
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self.watchdog_usec = 0
        wd = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        if wd and (not pid or pid == str(os.getpid())):
            try:
                self.watchdog_usec = max(0, int(wd))
            except ValueError:
                log.warning("ignoring WATCHDOG_USEC=%r: not an integer", wd)
        self._last_watchdog = 0.0
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def _target(self) -> str | bytes:
        assert self.address is not None
        if self.address.startswith("@"):
            return b"\0" + self.address[1:].encode()
        return self.address

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; False when disabled or on error."""
        if not self.enabled or not assignments:
            return False
        msg = "\n".join(assignments).encode("utf-8")
        with self._lock:
            try:
                if self._sock is None:
                    self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.sendto(msg, self._target())
                self.sent += 1
                return True
            except OSError as e:
                self.errors += 1
                if self.errors <= 3:
                    log.warning("sd_notify to %s failed: %s", self.address, e)
                return False

    def ready(self, status: str | None = None) -> bool:
        lines = ["READY=1"] + ([f"STATUS={status}"] if status else [])
        return self.notify(*lines)

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text.replace(chr(10), ' ')}")

    def reloading(self) -> bool:
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self.notify("RELOADING=1", f"MONOTONIC_USEC={usec}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def watchdog(self, force: bool = False) -> bool:
        """``WATCHDOG=1``, at most every half watchdog interval (unless ``force``)."""
        if not self.watchdog_usec and not force:
            return False
        now = time.monotonic()
        if not force and now - self._last_watchdog < self.watchdog_usec / 2e6:
            return False
        self._last_watchdog = now
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None
