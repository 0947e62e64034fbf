"""A real mosquitto broker for the tests, on 127.0.0.1 at a free port with its own config, and a
paho subscriber that records every message it gets."""

from __future__ import annotations

import os
import pwd
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

MOSQUITTO = shutil.which("mosquitto") or ("/usr/sbin/mosquitto" if os.path.exists("/usr/sbin/mosquitto") else None)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_certs(directory: Path, name: str = "occ-test") -> dict[str, Path]:
    """A CA and a server certificate for 127.0.0.1/localhost signed by it, made with openssl."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.crt", "-days", "2", "-subj", f"/CN={name}-ca")
    run("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial",
        "-out", "server.crt", "-days", "2", "-extfile", "san.ext")
    return {"ca": d / "ca.crt", "cert": d / "server.crt", "key": d / "server.key"}


class Broker:
    """``mosquitto -c DIR/mosquitto.conf``: loopback only, anonymous, with persistence in DIR (so
    sessions and queued messages survive :meth:`restart`, as on a real installation); with
    ``certs`` (:func:`make_certs`), a TLS listener."""

    def __init__(self, directory: Path, port: int | None = None, certs: dict[str, Path] | None = None,
                 users: dict[str, str] | None = None) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.conf = self.dir / "mosquitto.conf"
        self.log = self.dir / "mosquitto.log"
        if users:  # a password file made by mosquitto's own mosquitto_passwd
            pw = self.dir / "passwd"
            for i, (user, password) in enumerate(users.items()):
                subprocess.run(["mosquitto_passwd", "-b", *(["-c"] if i == 0 else []), str(pw), user, password],
                               check=True, capture_output=True)
        self.conf.write_text(
            f"listener {self.port} 127.0.0.1\n"
            + ("allow_anonymous false\n" f"password_file {self.dir / 'passwd'}\n" if users else
               "allow_anonymous true\n")
            + "persistence true\n"
            f"persistence_location {self.dir}/\n"
            "autosave_interval 0\n"  # the database is written when the broker stops
            f"user {pwd.getpwuid(os.getuid()).pw_name}\n"  # root would otherwise become 'mosquitto'
            "log_dest stderr\n"
            "log_type error\nlog_type warning\nlog_type notice\n"
            + (f"cafile {certs['ca']}\ncertfile {certs['cert']}\nkeyfile {certs['key']}\n" if certs else ""))
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        assert self.proc is None
        self._stderr = open(self.log, "ab")
        self.proc = subprocess.Popen([MOSQUITTO, "-c", str(self.conf)], stdout=self._stderr,
                                     stderr=self._stderr)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mosquitto exited: {self.log.read_text()}")
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.2).close()
                return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError(f"mosquitto did not listen on {self.port}: {self.log.read_text()}")

    def stop(self) -> None:
        if self.proc is None:
            return
        self.proc.send_signal(signal.SIGTERM)  # mosquitto saves its database and exits
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
        self.proc = None
        self._stderr.close()

    def restart(self) -> None:
        self.stop()
        self.start()

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"


class Subscriber:
    """A paho client subscribed to ``topic`` with a persistent MQTT 5 session (it gets what was
    published while it or the broker was away), recording ``(topic, payload, retain)``."""

    def __init__(self, port: int, topic: str, client_id: str = "test-subscriber", qos: int = 2,
                 ca: Path | None = None, user: tuple[str, str] | None = None) -> None:
        import paho.mqtt.client as mqtt
        from paho.mqtt.packettypes import PacketTypes
        from paho.mqtt.properties import Properties

        self.topic, self.qos = topic, qos
        self.messages: list[tuple[str, bytes, bool]] = []
        self.subscribed = threading.Event()
        self.subscribes = 0  # SUBACKs so far (one per connection that had no session)
        self._lock = threading.Lock()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id, protocol=mqtt.MQTTv5)
        self.client.on_connect = self._on_connect
        self.client.on_subscribe = self._on_subscribe
        self.client.on_message = self._on_message
        self.client.reconnect_delay_set(1, 1)
        if ca is not None:
            self.client.tls_set(ca_certs=str(ca))
        if user is not None:
            self.client.username_pw_set(*user)
        props = Properties(PacketTypes.CONNECT)
        props.SessionExpiryInterval = 600
        self.client.connect("127.0.0.1", port, keepalive=10, clean_start=mqtt.MQTT_CLEAN_START_FIRST_ONLY,
                            properties=props)
        self.client.loop_start()
        assert self.subscribed.wait(10), "the subscriber did not subscribe"

    def _on_connect(self, client, userdata, flags, reason_code, properties=None) -> None:
        if not flags.session_present:
            client.subscribe(self.topic, qos=self.qos)
        else:
            self.subscribed.set()

    def _on_subscribe(self, *args) -> None:
        self.subscribes += 1
        self.subscribed.set()

    def _on_message(self, client, userdata, msg) -> None:
        with self._lock:
            self.messages.append((msg.topic, bytes(msg.payload), bool(msg.retain)))

    def received(self) -> list[tuple[str, bytes, bool]]:
        with self._lock:
            return list(self.messages)

    def wait_for(self, pred, timeout: float = 15.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred(self.received()):
                return True
            time.sleep(0.05)
        return pred(self.received())

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
