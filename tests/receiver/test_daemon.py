"""The daemon's threads, counters, systemd notifications and signals."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import serial

from daemon_support import NullModem, SlowDecoder, make_capture, read_exactly, tiny_capture
from tools_support import time_limit
from receiver.io.cameras.v4l2 import V4l2Camera
from receiver.service.cli import main
from receiver.service.config import resolve
from receiver.service.daemon import Daemon, default_camera_factory


def test_frames_the_decoder_cannot_keep_up_with_are_counted(tmp_path):
    cap = tiny_capture(tmp_path / "c", 30, fps=100.0)
    s = resolve({"replay": str(cap), "pace": True, "frame_queue": 1, "stats_interval": 0.0, "stdout": False})
    dec = SlowDecoder(delay=0.05)
    d = Daemon(s, decoder_factory=lambda scene, st: dec, sinks=[])
    assert d.run() == 0
    c = d.stats.snapshot()["counts"]
    assert c["frames_in"] == 30
    assert c["frames_dropped"] > 5  # 100 fps in, 20 fps decoded
    assert c["frames_decoded"] + c["frames_dropped"] + c["frames_unprocessed"] == 30  # none silently lost
    assert len(dec.seen) == c["frames_decoded"] and dec.seen == sorted(dec.seen)
    assert c["packets"] == c["frames_decoded"] and c["rejected"] == c["frames_decoded"]


def test_replay_at_full_speed_loses_nothing(tmp_path):
    cap = tiny_capture(tmp_path / "c", 30, fps=100.0)
    s = resolve({"replay": str(cap), "frame_queue": 1, "stats_interval": 0.0, "stdout": False})
    dec = SlowDecoder(delay=0.002)
    d = Daemon(s, decoder_factory=lambda scene, st: dec, sinks=[])
    assert d.run() == 0
    assert dec.seen == list(range(30)) and d.stats["frames_dropped"] == 0


def test_camera_failures_restart_it_with_backoff(tmp_path):
    video = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for i in range(5):
        vw.write(np.full((24, 32, 3), 30 * i, np.uint8))
    vw.release()
    opens = []

    def factory(dev):  # the first two opens fail as an unplugged camera would, then the file plays
        opens.append(time.monotonic())
        return cv2.VideoCapture(str(tmp_path / "missing.avi") if len(opens) <= 2 else str(video))

    s = resolve({"camera": "v4l2", "width": 32, "height": 24, "fps": 10.0, "stats_interval": 0.0,
                 "stdout": False, "frame_queue": 16})  # room for whole passes: no drop on a loaded machine
    holder = {}

    def on_frame(frame):
        if len(dec.seen) == 12:
            holder["d"].request_stop()

    dec = SlowDecoder(on_frame=on_frame)
    d = Daemon(s, camera_factory=lambda st: V4l2Camera(default_camera_factory(st).requested, device="cam",
                                                       capture_factory=factory),
               decoder_factory=lambda scene, st: dec, sinks=[], restart_backoff=(0.05, 0.2))
    holder["d"] = d
    t0 = time.monotonic()
    assert d.run() == 0
    assert time.monotonic() - t0 < 10
    # 2 failed starts, then the 5-frame file ends (a camera failure) twice before frame 12
    assert d.stats["camera_restarts"] >= 4 and len(opens) >= 4
    assert dec.seen[:12] == [0, 1, 2, 3, 4] * 2 + [0, 1]
    gaps = np.diff(opens[:3])
    assert gaps[0] >= 0.05 and gaps[1] >= 0.1  # back-off doubles


@pytest.fixture
def notify_socket(tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = str(tmp_path / "notify.sock")
    s.bind(path)
    s.settimeout(time_limit(10.0))
    yield path, s
    s.close()


def _messages(sock, until: str, timeout: float = 20.0) -> list[str]:
    got = []
    end = time.monotonic() + time_limit(timeout)
    while time.monotonic() < end:
        try:
            m = sock.recv(4096).decode()
        except socket.timeout:
            break
        got.append(m)
        if m.startswith(until):
            return got
    raise AssertionError(f"no {until!r} among {got}")


def test_replay_notifies_systemd(tmp_path, monkeypatch, notify_socket):
    path, sock = notify_socket
    cap = make_capture(tmp_path / "cap", n_frames=2)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "1000")  # ping on every frame
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert main(["--replay", str(cap), "--stats-interval", "0.001", "--no-stdout"]) == 0
    msgs = _messages(sock, "STOPPING=1")
    assert msgs[0].startswith("READY=1\nSTATUS=streaming")
    # a ping per turn of the main loop and per frame decoded (the first frames are held, then decoded)
    assert msgs.count("WATCHDOG=1") >= 2
    status = [m for m in msgs if m.startswith("STATUS=")]
    assert status and "packets" in status[-1] and "frames 2/2" in status[-1]
    assert msgs[-1] == "STOPPING=1"


def _start(args, env_extra, tmp_path):
    env = dict(os.environ, **env_extra)
    return subprocess.Popen([sys.executable, "-m", "receiver.service.cli", *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)


def test_sigterm_finishes_the_frame_flushes_and_exits_0(tmp_path, notify_socket):
    path, sock = notify_socket
    cap = make_capture(tmp_path / "cap", n_frames=6, fps=2.0)
    modem = NullModem(tmp_path)
    consumer = serial.Serial(modem.port_b, timeout=0.2)
    try:
        p = _start(["--replay", str(cap), "--pace", "--serial", modem.port_a], {"NOTIFY_SOCKET": path}, tmp_path)
        _messages(sock, "READY=1")
        time.sleep(1.2)  # two or three frames in
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=time_limit(20))
        assert p.returncode == 0, err
        assert "STOPPING=1" in _messages(sock, "STOPPING=1")
        data = read_exactly(consumer, 1 << 16, timeout=1.0)
    finally:
        consumer.close()
        modem.close()
    lines = data.decode().splitlines()
    assert lines, err
    for line in lines:
        json.loads(line)  # only whole lines went out
    frames = {json.loads(l)["frame"] for l in lines}
    assert frames <= {0, 1, 2, 3} and 0 in frames  # stopped early, nothing after the signal's frame
    assert "frames:" in err


def test_sighup_reloads_the_config(tmp_path, notify_socket):
    path, sock = notify_socket
    # 10 frames at 2 fps: frames left for the third session (each session holds its first frames, and a
    # reload decodes them before it restarts the source after them)
    cap = make_capture(tmp_path / "cap", n_frames=10, fps=2.0)
    conf = tmp_path / "occ-rx.toml"
    conf.write_text(f'replay = "{cap}"\npace = true\nequalizer = "none"\n')
    p = _start(["--config", str(conf), "--no-stdout"], {"NOTIFY_SOCKET": path}, tmp_path)
    try:
        _messages(sock, "READY=1")
        conf.write_text("this is not toml\n")
        p.send_signal(signal.SIGHUP)  # a bad config is reported and the old settings stay
        _messages(sock, "RELOADING=1")
        _messages(sock, "READY=1")
        conf.write_text(f'replay = "{cap}"\npace = true\nequalizer = "cae"\nlog-level = "debug"\n')
        p.send_signal(signal.SIGHUP)
        _messages(sock, "RELOADING=1")
        _messages(sock, "READY=1")
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=time_limit(20))
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "not valid TOML" in err and "keeping the previous settings" in err
    assert "reloaded settings from" in err
    assert "equalizer cae" in err  # the pipeline was rebuilt with the new equalizer
