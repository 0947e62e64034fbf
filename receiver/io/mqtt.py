"""An MQTT sink, for a fleet of receivers: every line under one topic per receiver.

    PREFIX/ID/packet    one message per packet line (the JSON line, UTF-8, no newline)
    PREFIX/ID/message   one per message line
    PREFIX/ID/stats     one per stats line
    PREFIX/ID/status    retained "online" while connected; "offline" (retained) when the sink
                        closes, and as the last will when the receiver vanishes

Any other line class goes to ``PREFIX/ID/<class>``.  paho-mqtt (the optional extra ``mqtt``) is
imported only when the sink is built.

Like :class:`receiver.io.sinks.SerialSink`, lines wait in a bounded queue while the broker is
unreachable (``capacity`` lines, those sent and not yet acknowledged included); beyond it the
oldest waiting line is dropped and counted.  paho's network thread reconnects with back-off.
The client speaks MQTT 5 with client id ``occ-rx-ID`` (clean start on the first connection only,
so the session survives a reconnect to the same broker) and resends every line the broker had
not acknowledged.  QoS 1 (the default) is at least once: a line is never lost within the queue,
and a line that was in flight at the very moment a broker died may arrive twice.  QoS 2 is
exactly once only with a broker that keeps its sessions across a restart; mosquitto 2.0.11 with
``persistence true`` did not (measured: it answered a resent PUBREL with PUBCOMP and the line
was lost), so QoS 2 is not recommended across broker restarts.
"""

from __future__ import annotations

import logging
import re
import socket
import threading
import time
from collections import OrderedDict, deque

from receiver.io.sinks import QueuedSink, SinkError

log = logging.getLogger("occ-rx.mqtt")

_TOPIC_LEVEL = re.compile(r"^[^/+#\x00]+$")


def parse_broker(text: str, tls: bool = False) -> tuple[str, int]:
    """``HOST``, ``HOST:PORT``, ``mqtt://HOST[:PORT]`` or ``mqtts://...`` -> (host, port); the port
    is 1883 by default, 8883 with TLS."""
    t = str(text).strip()
    for scheme in ("mqtt://", "mqtts://"):
        if t.startswith(scheme):
            t = t[len(scheme):].rstrip("/")
            tls = tls or scheme == "mqtts://"
    host, sep, port = t.rpartition(":") if t.count(":") == 1 else (t, "", "")
    if not sep:
        host, port = t, "8883" if tls else "1883"
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SinkError(f"mqtt broker {text!r} is not HOST or HOST:PORT (e.g. localhost:1883)")
    return host, int(port)


def check_topic(prefix: str, receiver_id: str) -> None:
    if not prefix or any(not _TOPIC_LEVEL.match(level) for level in prefix.split("/")):
        raise SinkError(f"mqtt-topic {prefix!r} must be topic levels separated by '/', without '+', '#' "
                        "or empty levels")
    if not _TOPIC_LEVEL.match(receiver_id or ""):
        raise SinkError(f"mqtt-id {receiver_id!r} must be one topic level: no '/', '+' or '#', not empty")


def _import_paho():
    try:
        import paho.mqtt.client as mqtt
    except ModuleNotFoundError:
        raise SinkError("the MQTT sink needs paho-mqtt: pip install 'occ-rx[mqtt]' "
                        "(or pip install paho-mqtt)") from None
    if not hasattr(mqtt, "CallbackAPIVersion"):
        raise SinkError(f"the MQTT sink needs paho-mqtt 2.0 or newer (found {getattr(mqtt, '__version__', '?')})")
    return mqtt


class MqttSink(QueuedSink):
    """Publish every line to an MQTT broker.

    Args:
        broker: ``HOST`` or ``HOST:PORT``.
        receiver_id: this receiver's topic level (default: the host name).
        topic_prefix: the levels before it (default ``occ-rx``).
        qos: 0, 1 or 2 for the lines and the status.
        capacity: lines that may wait (sent-but-unacknowledged included).
        window: lines sent and not yet acknowledged at a time.
        username, password: broker credentials, if it wants them.
        backoff_initial, backoff_max: reconnect delays in seconds.
    """

    name = "mqtt"

    def __init__(self, broker: str, receiver_id: str | None = None, topic_prefix: str = "occ-rx", qos: int = 1,
                 capacity: int = 1024, window: int = 16, username: str | None = None,
                 password: str | None = None, tls: bool = False, ca_file: str | None = None,
                 keepalive: int = 30, backoff_initial: float = 0.5,
                 backoff_max: float = 10.0, session_expiry: int = 3600) -> None:
        mqtt = _import_paho()
        self.tls = bool(tls or ca_file or str(broker).strip().startswith("mqtts://"))
        self.host, self.port = parse_broker(broker, self.tls)
        self.receiver_id = receiver_id or socket.gethostname().split(".")[0]
        self.prefix = topic_prefix.strip("/") if topic_prefix else topic_prefix
        check_topic(self.prefix, self.receiver_id)
        if qos not in (0, 1, 2):
            raise SinkError(f"mqtt-qos must be 0, 1 or 2, got {qos!r}")
        if capacity < 1:
            raise SinkError(f"mqtt queue capacity must be at least 1, got {capacity}")
        self.qos = int(qos)
        self.capacity = int(capacity)
        self.window = max(1, int(window))
        self.base = f"{self.prefix}/{self.receiver_id}"
        self.label = f"mqtt {self.host}:{self.port}"
        self.status_topic = f"{self.base}/status"
        self._mqtt = mqtt
        self._cond = threading.Condition()
        self._queue: deque[tuple[str, bytes]] = deque()
        self._taking: tuple[str, bytes] | None = None  # popped, being handed to paho
        self._unacked: OrderedDict[int, tuple[str, bytes]] = OrderedDict()
        self._early: set[int] = set()  # acknowledgements that came before publish() returned
        self._closing = False
        self._deadline = float("inf")
        self.sent = 0  # lines the broker acknowledged (QoS 0: handed to the socket)
        self.dropped = 0
        self.lost_at_exit = 0
        self.reconnects = 0
        self.connected = False
        self._was_connected = False
        self._down_since: float | None = None

        from paho.mqtt.packettypes import PacketTypes
        from paho.mqtt.properties import Properties

        c = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"occ-rx-{self.receiver_id}",
                        protocol=mqtt.MQTTv5)
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = int(session_expiry)
        if username:
            c.username_pw_set(username, password)
        if self.tls:  # the broker's certificate is verified: against ca_file, or the system's CAs
            import ssl

            try:
                c.tls_set(ca_certs=ca_file or None, cert_reqs=ssl.CERT_REQUIRED)
            except (OSError, ssl.SSLError, ValueError) as e:
                raise SinkError(f"mqtt-ca {ca_file!r}: cannot use it for TLS: {e}") from None
        c.will_set(self.status_topic, b"offline", qos=max(1, self.qos), retain=True)
        c.reconnect_delay_set(min_delay=max(1, round(backoff_initial)), max_delay=max(1, round(backoff_max)))
        c.max_inflight_messages_set(self.window + 1)  # the window plus the status message
        c.max_queued_messages_set(0)  # unbounded inside paho: our own queue is the bound
        c.on_connect = self._on_connect
        c.on_disconnect = self._on_disconnect
        c.on_publish = self._on_publish
        c.on_connect_fail = self._on_connect_fail
        self._fail_logged = False
        self._client = c
        try:
            c.connect_async(self.host, self.port, keepalive=keepalive,
                            clean_start=mqtt.MQTT_CLEAN_START_FIRST_ONLY, properties=props)
        except (OSError, ValueError) as e:
            raise SinkError(f"mqtt broker {broker!r}: {e}") from None
        c.loop_start()  # paho's network thread: connects, reconnects with back-off
        self._thread = threading.Thread(target=self._run, name="mqtt-sink", daemon=True)
        self._thread.start()
        log.info("publishing to %s://%s:%d under %s/ (QoS %d)", "mqtts" if self.tls else "mqtt", self.host,
                 self.port, self.base, self.qos)

    # -- paho callbacks (network thread) ----------------------------------------
    def _on_connect(self, client, userdata, flags, reason_code, properties=None) -> None:
        if reason_code.is_failure:  # e.g. bad credentials: paho retries with back-off; say it once
            if not self._fail_logged:
                self._fail_logged = True
                log.warning("mqtt %s:%d refused the connection: %s; retrying with back-off", self.host,
                            self.port, reason_code)
            return
        client.publish(self.status_topic, b"online", qos=max(1, self.qos), retain=True)
        with self._cond:
            self.connected = True
            if self._was_connected:
                self.reconnects += 1
                log.info("mqtt %s:%d: reconnected after %.1f s; %d lines waiting", self.host, self.port,
                         time.monotonic() - (self._down_since or time.monotonic()), self._pending())
            self._was_connected = True
            self._down_since = None
            self._fail_logged = False
            self._cond.notify_all()

    def _on_connect_fail(self, client, userdata) -> None:
        if not self._fail_logged:  # once until the next successful connection
            self._fail_logged = True
            log.warning("mqtt %s:%d: cannot connect%s; retrying with back-off while lines wait in the queue",
                        self.host, self.port, " (TLS: does mqtt-ca hold the CA that signed the broker's "
                        "certificate, and does the certificate name this host?)" if self.tls else "")

    def _on_disconnect(self, client, userdata, flags, reason_code, properties=None) -> None:
        with self._cond:
            was = self.connected
            self.connected = False
            if was:
                self._down_since = time.monotonic()
            self._cond.notify_all()
        if was and not self._closing:
            log.warning("mqtt %s:%d: connection lost (%s); lines wait in the queue (capacity %d) while "
                        "it reconnects", self.host, self.port, reason_code, self.capacity)

    def _on_publish(self, client, userdata, mid, reason_code=None, properties=None) -> None:
        with self._cond:
            if self._unacked.pop(mid, None) is not None:
                self.sent += 1
            else:
                self._early.add(mid)  # a status message, or an ack faster than publish() returned
            self._cond.notify_all()

    # -- producer side (decoder thread) -----------------------------------------
    def _in_flight(self) -> int:
        return (self._taking is not None) + len(self._unacked)

    def _pending(self) -> int:
        return len(self._queue) + self._in_flight()

    @property
    def pending(self) -> int:
        with self._cond:
            return self._pending()

    def topic(self, line_class: str) -> str:
        return f"{self.base}/{line_class}"

    def publish(self, line) -> None:
        d = line.to_dict()
        item = (self.topic(str(d.get("class", "packet"))), line.to_json_line().rstrip("\n").encode("utf-8"))
        self._enqueue(item)

    # -- writer thread ---------------------------------------------------------
    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    now = time.monotonic()
                    if self._closing and (now >= self._deadline or not (self._queue or self._unacked)):
                        return
                    if self.connected and self._queue and len(self._unacked) < self.window:
                        break
                    self._cond.wait(min(0.5, max(0.01, self._deadline - now)))
                self._taking = self._queue.popleft()
                topic, payload = self._taking
            # never call paho while holding our lock: its network thread calls _on_publish under its own
            info = self._client.publish(topic, payload, qos=self.qos, retain=False)
            with self._cond:
                self._taking = None
                if info.rc not in (self._mqtt.MQTT_ERR_SUCCESS, self._mqtt.MQTT_ERR_NO_CONN):
                    self._queue.appendleft((topic, payload))  # paho did not take it: try again
                    self._cond.wait(0.1)
                elif self.qos == 0:
                    self.sent += 1
                elif info.mid in self._early:
                    self._early.discard(info.mid)
                    self.sent += 1
                else:
                    self._unacked[info.mid] = (topic, payload)

    # -- shutdown --------------------------------------------------------------
    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued for at most ``timeout`` seconds, mark the receiver offline, stop."""
        self._stop_thread(timeout)
        with self._cond:
            self.lost_at_exit += len(self._queue) + len(self._unacked)
            self._queue.clear()
            self._unacked.clear()
        if self.connected:
            info = self._client.publish(self.status_topic, b"offline", qos=max(1, self.qos), retain=True)
            try:
                info.wait_for_publish(timeout=min(2.0, max(0.1, timeout)))
            except (RuntimeError, ValueError):
                pass
        self._client.disconnect()
        self._client.loop_stop()
        if self.lost_at_exit:
            log.warning("mqtt %s:%d: %d lines could not be delivered before the %.1f s flush limit",
                        self.host, self.port, self.lost_at_exit, timeout)

    def counters(self) -> dict:
        with self._cond:
            return {"connected": self.connected, "sent": self.sent, "queued": self._pending(),
                    "dropped": self.dropped, "reconnects": self.reconnects}

    def info(self) -> str:
        c = self.counters()
        return (f"mqtt {'up' if c['connected'] else 'down'} sent {c['sent']} queued {c['queued']} "
                f"dropped {c['dropped']}" + (f" reconnects {c['reconnects']}" if c["reconnects"] else ""))
