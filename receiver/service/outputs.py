"""The daemon's sinks: built from the settings, rebuilt on SIGHUP when their settings change.

Adding an output is two small steps: a sink class with ``name``, ``publish(packet)``,
``close(timeout)`` and ``info()`` (see :class:`receiver.io.sinks.Sink`), and a builder here,
``build_x(settings, stdout) -> Sink | None`` appended to :data:`SINK_BUILDERS` together with
the settings it reads in :data:`SINK_SETTINGS` (so a reload knows when to rebuild).
"""

from __future__ import annotations

import logging
from typing import Callable, Iterable, TextIO

from receiver.io.sinks import SerialSink, Sink, StdoutSink
from receiver.service.config import Settings
from receiver.types import Packet

log = logging.getLogger("occ-rx")

SinkBuilder = Callable[[Settings, "TextIO | None"], "Sink | None"]


def build_stdout(s: Settings, stdout: TextIO | None) -> Sink | None:
    return StdoutSink(stdout) if s.stdout else None


def build_serial(s: Settings, stdout: TextIO | None) -> Sink | None:
    if not s.serial:
        return None
    log.info("publishing %s on %s at %d baud", s.serial_format, s.serial, s.baud)
    return SerialSink(s.serial, baudrate=s.baud, fmt=s.serial_format, capacity=s.serial_queue,
                      write_timeout=s.serial_write_timeout)


#: every output, in publishing order
SINK_BUILDERS: list[SinkBuilder] = [build_stdout, build_serial]
#: the settings the builders read: a reload that changes none of them keeps the sinks (and their queues)
SINK_SETTINGS: list[str] = ["stdout", "serial", "baud", "serial_format", "serial_queue", "serial_write_timeout"]


class Outputs:
    """The sinks of a daemon.

    Args:
        settings: the resolved settings the sinks are built from.
        stdout: stream of the stdout sink (default ``sys.stdout``).
        sinks: given sinks instead (tests, embedding); they are kept across reloads.
    """

    def __init__(self, settings: Settings, stdout: TextIO | None = None,
                 sinks: Iterable[Sink] | None = None) -> None:
        self.stdout = stdout
        self.fixed = sinks is not None
        self.sinks: list[Sink] = list(sinks) if sinks is not None else self._build(settings)
        self._key = self._settings_key(settings)

    def _build(self, s: Settings) -> list[Sink]:
        built = (builder(s, self.stdout) for builder in SINK_BUILDERS)
        return [sink for sink in built if sink is not None]

    @staticmethod
    def _settings_key(s: Settings) -> tuple:
        return tuple(s.get(k) for k in SINK_SETTINGS)

    def publish(self, packet: Packet) -> None:
        for sink in self.sinks:
            sink.publish(packet)

    def reload(self, new: Settings, flush_timeout: float) -> None:
        """Rebuild the sinks if their settings changed (the old ones are flushed and closed first)."""
        key = self._settings_key(new)
        if self.fixed or key == self._key:
            return
        self.close(flush_timeout)
        self.sinks = self._build(new)
        self._key = key

    def close(self, timeout: float) -> None:
        for sink in self.sinks:
            sink.close(timeout)

    def info(self) -> str:
        """The sinks' counters (stdout left out: it says nothing the packet count does not)."""
        return ", ".join(s.info() for s in self.sinks if s.name != "stdout")
