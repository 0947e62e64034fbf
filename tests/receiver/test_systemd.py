"""The systemd unit (checked by systemd-analyze) and the sd_notify protocol on real sockets."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from receiver.service.sdnotify import Notifier, under_systemd

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "occ-rx.service"
MAX_EXPOSURE = 1.5  # systemd-analyze security's scale: 0 = locked down .. 10 = unprotected


def _analyze() -> str:
    exe = shutil.which("systemd-analyze")
    assert exe, "systemd-analyze is missing: install the 'systemd' package (.ci/run does)"
    return exe


@pytest.fixture
def unit_copy(tmp_path):
    """The unit with ExecStart pointing at this checkout's occ-rx (verify checks it exists)."""
    occ_rx = Path(sys.executable).with_name("occ-rx")
    assert occ_rx.exists(), f"{occ_rx} missing: pip install -e . first"
    text = UNIT.read_text().replace("/opt/occ-rx/bin/occ-rx", str(occ_rx))
    path = tmp_path / "occ-rx.service"
    path.write_text(text)
    return path


def test_unit_has_what_the_issue_requires():
    text = UNIT.read_text()
    for line in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "DynamicUser=yes",
                 "SupplementaryGroups=video dialout", "ProtectSystem=strict", "NoNewPrivileges=yes",
                 "CapabilityBoundingSet=\n", "ExecReload=/bin/kill -HUP $MAINPID",
                 "DeviceAllow=char-video4linux rw", "DeviceAllow=char-media rw",
                 "DeviceAllow=char-dma_heap rw", "DeviceAllow=char-ttyAMA rw"):
        assert line in text, line


def test_systemd_analyze_verify_accepts_the_unit(unit_copy):
    r = subprocess.run([_analyze(), "verify", str(unit_copy)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    complaints = [l for l in (r.stdout + r.stderr).splitlines() if "occ-rx.service" in l]
    assert not complaints, complaints


def test_systemd_analyze_security_score(unit_copy):
    r = subprocess.run([_analyze(), "security", "--offline=yes", "--no-pager", str(unit_copy)],
                       capture_output=True, text=True, timeout=60)
    out = r.stdout + r.stderr
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+) (\w+)", out)
    assert m, out[-2000:]
    score = float(m.group(1))
    print(f"systemd-analyze security: {score} {m.group(2)}")
    assert score <= MAX_EXPOSURE, out[-3000:]
    doc = (ROOT / "docs" / "daemon.md").read_text()
    assert f"**{score:.1f} {m.group(2)}**" in doc, "record the current security score in docs/daemon.md"


@pytest.fixture
def notify_socket(tmp_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    s.bind(str(path))
    s.settimeout(2.0)
    yield str(path), s
    s.close()


def test_notify_messages_reach_a_real_socket(notify_socket):
    path, sock = notify_socket
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())})
    assert n.enabled and n.watchdog_usec == 2_000_000
    assert n.ready("streaming")
    assert sock.recv(4096) == b"READY=1\nSTATUS=streaming"
    assert n.status("frames 10\npackets 3")
    assert sock.recv(4096) == b"STATUS=frames 10 packets 3"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert not n.watchdog()  # rate limited to half the interval
    assert n.reloading()
    msg = sock.recv(4096).decode()
    assert msg.startswith("RELOADING=1\nMONOTONIC_USEC=") and int(msg.split("=")[-1]) > 0
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"


def test_notify_abstract_socket():
    name = f"occ-rx-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(2.0)
    try:
        assert Notifier({"NOTIFY_SOCKET": "@" + name}).ready()
        assert s.recv(100) == b"READY=1"
    finally:
        s.close()


def test_notify_is_a_noop_outside_systemd():
    n = Notifier({})
    assert not n.enabled and not n.ready() and not n.watchdog(force=True)
    assert not under_systemd({}) and under_systemd({"INVOCATION_ID": "abc"})


def test_watchdog_for_another_pid_is_ignored():
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"}).watchdog_usec == 0


def test_restart_policy_matches_the_exit_statuses():
    """Exit 2 (bad settings) is never restarted, exit 1 (failure) and a missed watchdog always are,
    and the unit never gives up (a camera plugged in late must not find the unit failed)."""
    from receiver.service.daemon import EXIT_CONFIG, EXIT_FAILURE

    text = UNIT.read_text()
    assert f"RestartPreventExitStatus={EXIT_CONFIG}\n" in text and EXIT_FAILURE != EXIT_CONFIG
    assert "StartLimitIntervalSec=0\n" in text and "StartLimitBurst" not in text
    docs = (UNIT.parents[1] / "docs" / "daemon.md").read_text()
    for code in ("| 0 |", "| 1 |", "| 2 |"):
        assert code in docs, code
