"""The MQTT sink against a REAL mosquitto broker (Debian package mosquitto) that each test starts
on 127.0.0.1 at a free port with its own config, and stops.

* ``occ-rx --replay ... --mqtt ...`` end to end: every packet line once under
  ``occ-rx/ID/packet``, byte for byte the line of standard output, one final stats line under
  ``occ-rx/ID/stats``, the retained status ``online`` then ``offline``;
* the broker goes away and comes back while the daemon runs: the lines that fit the queue
  arrive, each exactly once and in order, those beyond it are dropped oldest first and counted;
* bad settings are one-line errors (exit 2), and a missing paho-mqtt says how to install it.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time

import pytest

from daemon_support import make_capture
from mqtt_support import Broker, Subscriber
from receiver.io.sinks import SinkError
from receiver.service.cli import main
from receiver.service.config import resolve
from receiver.service.daemon import Daemon
from test_daemon import SlowDecoder, tiny_capture
from tools_support import need_program


@pytest.fixture
def broker(tmp_path):
    need_program("mosquitto", "mosquitto")
    b = Broker(tmp_path / "broker")
    yield b
    b.stop()


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("mqtt") / "cap")


def _run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def _by_topic(messages, topic):
    return [payload for t, payload, _ in messages if t == topic]


def test_replay_publishes_every_line_once(broker, capture):
    sub = Subscriber(broker.port, "occ-rx/rx-test/#")
    try:
        code, out, err = _run_cli(["--replay", str(capture), "--mqtt", broker.address, "--mqtt-id", "rx-test",
                                   "--stats-lines", "--stdout", "--log-level", "warning"])
        assert code == 0, err
        lines = out.splitlines()
        packets = [l for l in lines if json.loads(l)["class"] == "packet"]
        assert len(packets) >= 12 and len(lines) == len(packets) + 1  # one stats line at the end
        assert sub.wait_for(lambda m: len(_by_topic(m, "occ-rx/rx-test/stats")) == 1)
        time.sleep(0.3)  # anything extra would have arrived by now
        got = sub.received()
        assert [p.decode() for p in _by_topic(got, "occ-rx/rx-test/packet")] == packets
        (stats,) = _by_topic(got, "occ-rx/rx-test/stats")
        assert stats.decode() == lines[-1]
        st = json.loads(stats)
        assert st["class"] == "stats" and st["packets"] == len(packets) and st["frames_decoded"] == 4
        assert st["time"].endswith("Z") and "mqtt" in st["sinks"] and "stdout" in st["sinks"]
        assert _by_topic(got, "occ-rx/rx-test/status") == [b"online", b"offline"]
        assert {t for t, _, _ in got} == {"occ-rx/rx-test/packet", "occ-rx/rx-test/stats", "occ-rx/rx-test/status"}
    finally:
        sub.close()
    # a subscriber that comes later learns from the retained status that the receiver is gone
    late = Subscriber(broker.port, "occ-rx/rx-test/status", client_id="late")
    try:
        assert late.wait_for(lambda m: m == [("occ-rx/rx-test/status", b"offline", True)], timeout=5)
    finally:
        late.close()


def test_broker_goes_away_and_comes_back(broker, tmp_path):
    """30 frames, one packet each (a decoder STAND-IN); the broker stops before frame 10's line and
    starts again before frame 22's; 8 lines fit the queue, so frames 10-13 are dropped; frame 22
    waits until the sink is back."""
    cap = tiny_capture(tmp_path / "c", 30, fps=30.0)
    sub = Subscriber(broker.port, "occ-rx/rx-out/#")
    s = resolve({"replay": str(cap), "stats_interval": 0.0, "stdout": False, "mqtt": broker.address,
                 "mqtt_id": "rx-out", "mqtt_queue": 8, "flush_timeout": 20.0})
    state = {}

    def on_frame(frame):
        sink = d.sinks[0]
        if frame.index == 10:  # frames 0-9 acknowledged, nothing in flight: the broker goes away
            assert _wait(lambda: sink.sent == 10 and sink.pending == 0), sink.counters()
            broker.stop()
            state["down"] = time.monotonic()
            assert _wait(lambda: not sink.connected)
        if frame.index == 22:  # frames 10-21 queued (capacity 8): the broker comes back
            time.sleep(max(0.0, 3.5 - (time.monotonic() - state["down"])))
            broker.start()
            assert sub.wait_for(lambda m: sub.subscribes == 2, timeout=10), "the subscriber did not come back"
            # the sink's back-off (1, 2, 4 s) brings it back after the subscriber (every 1 s)
            state["sink_was_down"] = not sink.connected
            assert _wait(lambda: sink.connected and sink.pending == 0, timeout=15), sink.counters()

    dec = SlowDecoder(delay=0.02, on_frame=on_frame)  # 50 frames/s: each line acknowledged before the next
    d = Daemon(s, decoder_factory=lambda scene, st: dec)
    assert d.run() == 0
    assert state["sink_was_down"], "the sink reconnected before the subscriber: the test could not tell"
    sink = d.sinks[0]
    expected = [i for i in range(30) if not 10 <= i <= 13]
    assert sub.wait_for(lambda m: len(_by_topic(m, "occ-rx/rx-out/packet")) >= len(expected))
    time.sleep(0.5)
    frames = [json.loads(p)["frame"] for p in _by_topic(sub.received(), "occ-rx/rx-out/packet")]
    sub.close()
    assert frames == expected  # nothing that fitted the queue lost, no duplicate, in order
    assert sink.dropped == 4 and sink.sent == len(expected) and sink.lost_at_exit == 0
    assert sink.reconnects == 1


def _wait(pred, timeout=10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return pred()


@pytest.mark.parametrize("args, words", [
    (["--mqtt", "localhost:99999"], "is not HOST or HOST:PORT"),
    (["--mqtt", "localhost", "--mqtt-id", "a/b"], "mqtt-id 'a/b' must be one topic level"),
    (["--mqtt", "localhost", "--mqtt-topic", "x/+/y"], "mqtt-topic 'x/+/y'"),
])
def test_bad_mqtt_settings(capture, args, words):
    code, _, err = _run_cli(["--replay", str(capture), *args])
    assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_bad_mqtt_qos_in_a_config_file(tmp_path):
    from receiver.service.config import ConfigError, load_settings

    (tmp_path / "c.toml").write_text('mqtt = "localhost"\nmqtt-qos = 3\n')
    with pytest.raises(ConfigError, match="mqtt-qos must be one of 0, 1, 2, got 3"):
        load_settings({}, tmp_path / "c.toml")


def test_without_paho_the_sink_says_how_to_install_it(monkeypatch):
    from receiver.io import mqtt

    monkeypatch.setitem(sys.modules, "paho.mqtt.client", None)
    with pytest.raises(SinkError, match=r"pip install 'occ-rx\[mqtt\]'"):
        mqtt.MqttSink("localhost")


def test_systemd_dropin_opens_the_network_for_a_broker(tmp_path):
    """The unit with systemd/occ-rx.service.d/mqtt.conf applied (its [Service] section appended,
    as systemd merges a drop-in): systemd-analyze verifies it, and its security score is the one
    docs/consumers.md records."""
    import re
    import subprocess
    from pathlib import Path

    analyze = need_program("systemd-analyze", "systemd")
    root = Path(__file__).resolve().parents[2]
    dropin = (root / "systemd" / "occ-rx.service.d" / "mqtt.conf").read_text()
    assert "PrivateNetwork=no" in dropin and "RestrictAddressFamilies=AF_INET AF_INET6" in dropin
    occ_rx = Path(sys.executable).with_name("occ-rx")
    unit = tmp_path / "occ-rx.service"
    unit.write_text((root / "systemd" / "occ-rx.service").read_text().replace("/opt/occ-rx/bin/occ-rx", str(occ_rx))
                    + "\n" + dropin)
    r = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "occ-rx.service" not in r.stdout + r.stderr, r.stdout + r.stderr
    r = subprocess.run([analyze, "security", "--offline=yes", "--no-pager", str(unit)], capture_output=True,
                       text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+) (\w+)", r.stdout + r.stderr)
    assert m and float(m.group(1)) <= 2.0, r.stdout[-2000:]
    assert "✗ PrivateNetwork=" in r.stdout  # the drop-in took effect: the service has the network
    assert f"**{float(m.group(1)):.1f} {m.group(2)}**" in (root / "docs" / "consumers.md").read_text()


def test_the_example_config_names_known_keys(tmp_path):
    """systemd/occ-rx.toml's commented consumer keys, uncommented, are valid settings."""
    import re
    from pathlib import Path

    from receiver.service.config import read_config_file

    text = (Path(__file__).resolve().parents[2] / "systemd" / "occ-rx.toml").read_text()
    on = re.sub(r"(?m)^# ((?:mqtt|ax25|stats-lines)[\w-]* = )", r"\1", text)
    assert on.count("\nmqtt") == 8 and on.count("\nax25") == 2
    (tmp_path / "c.toml").write_text(on.replace('serial-format = "jsonl"', 'serial-format = "ax25"'))
    values = read_config_file(tmp_path / "c.toml")
    s = resolve(values)
    assert s.mqtt == "192.168.1.10:1883" and s.ax25_source == "N0CALL-1" and s.stats_lines is True


class _Message:
    """A line of the message layer's shape (class message, data_hex, text)."""

    def to_dict(self):
        return {"class": "message", "id": 1, "data_hex": "6869", "text": "hi"}

    def to_json_line(self):
        return json.dumps(self.to_dict()) + "\n"


def test_every_class_has_its_topic(broker):
    from receiver.io.mqtt import MqttSink
    from receiver.types import Line, Packet, utc_time, with_time

    sub = Subscriber(broker.port, "fleet/site-a/#")
    sink = MqttSink(broker.address, receiver_id="site-a", topic_prefix="fleet/", qos=1)
    try:
        now = utc_time()
        lines = [with_time(x, now) for x in (Packet(frame=1, row=2, data_bits="1", data_hex="80"), _Message(),
                                              Line("stats", {"packets": 1}), Line("weather", {"rain_mm": 0}))]
        for line in lines:
            sink.publish(line)
        assert _wait(lambda: sink.sent == 4 and sink.pending == 0), sink.counters()
    finally:
        sink.close(5.0)
    assert sub.wait_for(lambda m: len(m) == 6)  # four lines and the status online, offline
    sub.close()
    got = [(t, p) for t, p, _ in sub.received() if not t.endswith("/status")]
    assert got == [(f"fleet/site-a/{c}", line.to_json_line().rstrip("\n").encode())
                   for c, line in zip(("packet", "message", "stats", "weather"), lines)]
    assert all(json.loads(p)["time"] == now for _, p in got)


def test_tls_with_the_brokers_ca(tmp_path, capture):
    """A TLS listener with a certificate from a CA made here (openssl): with --mqtt-ca the replay's
    lines arrive; with another CA the sink never connects (the certificate is verified) and says
    what it lost at exit."""
    from mqtt_support import make_certs

    need_program("openssl", "openssl")
    need_program("mosquitto", "mosquitto")
    certs = make_certs(tmp_path / "pki")
    other = make_certs(tmp_path / "other", name="other")
    b = Broker(tmp_path / "tls-broker", certs=certs)
    try:
        sub = Subscriber(b.port, "occ-rx/rx-tls/#", client_id="tls-sub", ca=certs["ca"])
        try:
            code, out, err = _run_cli(["--replay", str(capture), "--mqtt", b.address, "--mqtt-id", "rx-tls",
                                       "--mqtt-ca", str(certs["ca"]), "--stdout", "--log-level", "warning"])
            assert code == 0, err
            packets = out.splitlines()
            assert sub.wait_for(lambda m: len(_by_topic(m, "occ-rx/rx-tls/packet")) == len(packets) >= 12)
            assert [p.decode() for p in _by_topic(sub.received(), "occ-rx/rx-tls/packet")] == packets
            code, out, err = _run_cli(["--replay", str(capture), "--mqtt", b.address, "--mqtt-id", "rx-bad",
                                       "--mqtt-ca", str(other["ca"]), "--flush-timeout", "2", "--stdout"])
            assert code == 0
            assert "mqtt down sent 0 queued 0 dropped 0" in err and "could not be delivered" in err
            assert "cannot connect (TLS: does mqtt-ca hold the CA" in err
            assert not any(t.startswith("occ-rx/rx-bad/") for t, _, _ in sub.received())
        finally:
            sub.close()
    finally:
        b.stop()
    code, _, err = _run_cli(["--replay", str(capture), "--mqtt", "localhost", "--mqtt-ca", str(tmp_path / "none.pem")])
    assert code == 2 and "cannot use it for TLS" in err and "Traceback" not in err


def test_user_name_and_password(tmp_path, capture):
    """A broker that wants a password (mosquitto_passwd): the right one from the config file
    delivers every line; a wrong one is refused, said once in the log, and nothing arrives."""
    need_program("mosquitto", "mosquitto")
    b = Broker(tmp_path / "auth-broker", users={"occ": "s3cret", "reader": "r"})
    try:
        sub = Subscriber(b.port, "occ-rx/#", client_id="auth-sub", user=("reader", "r"))
        try:
            conf = tmp_path / "occ-rx.toml"
            conf.write_text(f'mqtt = "{b.address}"\nmqtt-id = "rx-auth"\nmqtt-username = "occ"\n'
                            'mqtt-password = "s3cret"\n')
            code, out, err = _run_cli(["--config", str(conf), "--replay", str(capture), "--stdout",
                                       "--log-level", "warning"])
            assert code == 0, err
            packets = out.splitlines()
            assert sub.wait_for(lambda m: len(_by_topic(m, "occ-rx/rx-auth/packet")) == len(packets) >= 12)
            code, out, err = _run_cli(["--replay", str(capture), "--mqtt", b.address, "--mqtt-id", "rx-wrong",
                                       "--mqtt-username", "occ", "--mqtt-password", "wrong", "--flush-timeout", "3",
                                       "--stdout", "--log-level", "warning"])
            assert code == 0
            assert err.count("refused the connection") == 1 and "s3cret" not in err and "wrong" not in err
            assert not any(t.startswith("occ-rx/rx-wrong/") for t, _, _ in sub.received())
        finally:
            sub.close()
    finally:
        b.stop()


def test_a_reload_with_new_mqtt_settings_rebuilds_the_sink(broker):
    """Outputs.reload (what SIGHUP does) with another mqtt-id: the old sink marks its receiver
    offline and closes, the new one publishes under the new id; unchanged settings keep the sink."""
    from receiver.service.outputs import Outputs
    from receiver.types import Packet

    sub = Subscriber(broker.port, "occ-rx/#", client_id="reload-sub")
    a = resolve({"mqtt": broker.address, "mqtt_id": "rx-a"})
    out = Outputs(a)
    try:
        first = out.sinks[0]
        out.publish(Packet(frame=0, row=1, data_bits="1", data_hex="80"))
        assert _wait(lambda: first.sent == 1)
        out.reload(resolve({"mqtt": broker.address, "mqtt_id": "rx-a", "stats_lines": True}), 5.0)
        assert out.sinks[0] is first  # stats-lines is no sink setting
        out.reload(resolve({"mqtt": broker.address, "mqtt_id": "rx-b"}), 5.0)
        second = out.sinks[0]
        assert second is not first and second.receiver_id == "rx-b" and not first._thread.is_alive()
        out.publish(Packet(frame=1, row=1, data_bits="1", data_hex="80"))
        assert _wait(lambda: second.sent == 1)
    finally:
        out.close(5.0)
    assert sub.wait_for(lambda m: ("occ-rx/rx-b/status", b"offline", False) in m)
    got = [(t, p) for t, p, _ in sub.received()]
    sub.close()
    assert [t for t, _ in got if t.endswith("/packet")] == ["occ-rx/rx-a/packet", "occ-rx/rx-b/packet"]
    assert [(t, p) for t, p in got if t.endswith("/status")] == [
        ("occ-rx/rx-a/status", b"online"), ("occ-rx/rx-a/status", b"offline"),
        ("occ-rx/rx-b/status", b"online"), ("occ-rx/rx-b/status", b"offline")]


@pytest.mark.slow
def test_a_message_end_to_end_to_the_broker(broker, tmp_path):
    """message -> occ-tx (CSV waveform) -> occ-sim -> occ-rx --output messages --mqtt: the message
    arrives once under occ-rx/ID/message, with its text and the wall-clock time; the same line as
    standard output's."""
    from test_tx_link import _capture_from_tx

    cap = _capture_from_tx(tmp_path, "h90", "hello over mqtt", frames=40)
    sub = Subscriber(broker.port, "occ-rx/rx-msg/#", client_id="msg-sub")
    try:
        code, out, err = _run_cli(["--replay", str(cap), "--output", "messages", "--profile", "h90",
                                   "--mqtt", broker.address, "--mqtt-id", "rx-msg", "--stdout",
                                   "--log-level", "warning"])
        assert code == 0, err
        (line,) = out.splitlines()
        assert sub.wait_for(lambda m: len(_by_topic(m, "occ-rx/rx-msg/status")) == 2)
        got = sub.received()
    finally:
        sub.close()
    assert _by_topic(got, "occ-rx/rx-msg/message") == [line.encode()]
    d = json.loads(line)
    assert list(d)[:2] == ["class", "time"] and d["class"] == "message" and d["text"] == "hello over mqtt"
    assert not _by_topic(got, "occ-rx/rx-msg/packet")
