"""The daemon's sinks: built from the settings, rebuilt on SIGHUP when their settings change.

Adding an output is two small steps: a sink class with ``name``, ``publish(packet)``,
``close(timeout)`` and ``info()`` (see :class:`receiver.io.sinks.Sink`), and a builder here,
``build_x(settings, stdout) -> Sink | None`` appended to :data:`SINK_BUILDERS` together with
the settings it reads in :data:`SINK_SETTINGS` (so a reload knows when to rebuild).
"""

from __future__ import annotations

import logging
from typing import Callable, Iterable, TextIO

from receiver.io.sinks import SerialSink, Sink, SinkError, StdoutSink
from receiver.service.config import ConfigError, Settings
from receiver.types import JsonLine, utc_time, with_time

log = logging.getLogger("occ-rx")

SinkBuilder = Callable[[Settings, "TextIO | None"], "Sink | None"]


def build_stdout(s: Settings, stdout: TextIO | None) -> Sink | None:
    return StdoutSink(stdout) if s.stdout else None


def build_serial(s: Settings, stdout: TextIO | None) -> Sink | None:
    if not s.serial:
        return None
    framer = None
    if s.serial_format == "ax25":
        from receiver.io.ax25 import Ax25Error, UiFramer

        try:
            framer = UiFramer.parse(s.ax25_source, s.ax25_dest)
        except Ax25Error as e:
            raise ConfigError(str(e)) from None
    log.info("publishing %s on %s at %d baud", s.serial_format, s.serial, s.baud)
    return SerialSink(s.serial, baudrate=s.baud, fmt=s.serial_format, capacity=s.serial_queue,
                      write_timeout=s.serial_write_timeout, framer=framer)


def build_mqtt(s: Settings, stdout: TextIO | None) -> Sink | None:
    if not s.get("mqtt"):
        return None
    from receiver.io.mqtt import MqttSink  # paho-mqtt only when the sink is used

    try:
        return MqttSink(s.mqtt, receiver_id=s.mqtt_id, topic_prefix=s.mqtt_topic, qos=s.mqtt_qos,
                        capacity=s.mqtt_queue, username=s.mqtt_username, password=s.mqtt_password,
                        tls=s.mqtt_tls, ca_file=s.mqtt_ca)
    except SinkError as e:
        raise ConfigError(str(e)) from None


#: every output, in publishing order
SINK_BUILDERS: list[SinkBuilder] = [build_stdout, build_serial, build_mqtt]
#: the settings the builders read: a reload that changes none of them keeps the sinks (and their queues)
SINK_SETTINGS: list[str] = ["stdout", "serial", "baud", "serial_format", "serial_queue", "serial_write_timeout",
                            "ax25_source", "ax25_dest", "mqtt", "mqtt_id", "mqtt_topic", "mqtt_qos", "mqtt_queue",
                            "mqtt_username", "mqtt_password", "mqtt_tls", "mqtt_ca"]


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
        sinks: list[Sink] = []
        try:
            for builder in SINK_BUILDERS:
                sink = builder(s, self.stdout)
                if sink is not None:
                    sinks.append(sink)
        except Exception:
            for sink in sinks:  # those built already stop their threads
                sink.close(0.0)
            raise
        return sinks

    @staticmethod
    def _settings_key(s: Settings) -> tuple:
        return tuple(s.get(k) for k in SINK_SETTINGS)

    def publish(self, packet: JsonLine, now: str | None = None) -> None:
        """A packet or any other line (a message, a stats line) to every sink, with the wall-clock
        ``time`` ``now`` (default: this moment; the daemon passes one per frame) unless it has one."""
        line = with_time(packet, now or utc_time())
        for sink in self.sinks:
            sink.publish(line)

    def publish_stats(self, stats) -> None:
        """One stats line (``"class": "stats"``, ``--stats-lines``) with the counters of ``stats``
        and of every sink that keeps some."""
        from receiver.service.stats import stats_line

        counters = {sink.name: sink.counters() for sink in self.sinks if hasattr(sink, "counters")}
        self.publish(stats_line(stats, counters, time=utc_time()))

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
