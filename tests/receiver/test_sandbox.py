"""The receiver under the systemd unit's sandbox: its system-call filter (resolved by
``systemd-analyze``, loaded with libseccomp) and address families, without systemd as PID 1.

Skipped only where a tool is missing: ``systemd-analyze`` (package systemd), libseccomp
(libseccomp2) and, for the list of calls the receiver makes, ``strace``; the two tests that load
the filter also where the system refuses to load any filter (qemu-user, as in ``make
aarch64-check``: the skip gives what libseccomp answered).  ``.ci/run`` sets
OCC_RX_SANDBOX_REQUIRED=1, which turns that skip into a failure.
"""

from __future__ import annotations

import ctypes.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import unit_sandbox  # tests/receiver/unit_sandbox.py

HERE = Path(__file__).resolve().parent
needs_tools = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or ctypes.util.find_library("seccomp") is None,
    reason="needs systemd-analyze (systemd) and libseccomp (libseccomp2)")


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("sandbox") / "cap"
    subprocess.run([sys.executable, "-m", "receiver.tools.simulate", str(out), "-n", "6", "--keep-columns", "64",
                    "-q", "--seed", "3", "--source-rows", "0.03", "0.97"], check=True, timeout=300)
    return out


def _receiver(capture: Path) -> list[str]:
    return [sys.executable, "-m", "receiver.service.cli", "--replay", str(capture), "--threads", "2"]


# Calls a process makes only because it runs as root, which the unit's DynamicUser never is: sqlite (in
# onnxruntime's cache of its own settings) gives a file it creates back to the owner of its database
# with fchown when euid is 0.  Left out of the comparison when these tests run as root (CI does).
ROOT_ONLY = {"fchown", "fchownat", "chown", "lchown"}


def _env(home: Path) -> dict:
    return {**os.environ, "HOME": str(home), "PYTHONDONTWRITEBYTECODE": "1"}


@needs_tools
def test_filter_resolution_matches_the_unit():
    allowed = unit_sandbox.allowed_syscalls()
    assert {"read", "openat", "mmap", "futex", "clone3" if "clone3" in allowed else "clone"} <= allowed
    # the unit's deny lists hold: no privileged or resource calls beyond those given back
    for denied in ("reboot", "mount", "setuid", "setrlimit", "sched_setscheduler", "setpriority"):
        assert denied not in allowed, denied
    assert {"sched_setaffinity", "mbind", "set_mempolicy"} <= allowed  # given back for onnxruntime / OpenBLAS


@needs_tools
@pytest.mark.skipif(shutil.which("strace") is None, reason="needs strace")
def test_every_call_the_receiver_makes_is_allowed(capture, tmp_path):
    """strace the receiver (onnxruntime with 2 threads, OpenCV, numpy) decoding a capture: each system
    call it makes must be in the unit's allow list (denied ones would fail with EPERM under systemd)."""
    log = tmp_path / "strace.txt"
    r = subprocess.run(["strace", "-f", "-qq", "-o", str(log), *_receiver(capture)], capture_output=True,
                       text=True, timeout=600, env=_env(tmp_path))
    assert r.returncode == 0, r.stderr[-2000:]
    used = set()
    for line in log.read_text().splitlines():
        parts = line.split(None, 1)
        if len(parts) == 2 and "(" in parts[1] and not parts[1].startswith(("<...", "+++", "---")):
            used.add(parts[1].split("(", 1)[0])
    assert len(used) > 20  # the trace is real
    if os.geteuid() == 0:
        used -= ROOT_ONLY
    denied = sorted(used - unit_sandbox.allowed_syscalls())
    assert denied == [], f"the receiver calls {denied}, which systemd/occ-rx.service denies"


@pytest.fixture(scope="module")
def loadable():
    """Skips a test that loads the filter where no filter can be loaded (why: unit_sandbox.filter_refused)."""
    why = unit_sandbox.filter_refused()
    if why is not None:
        if os.environ.get("OCC_RX_SANDBOX_REQUIRED") == "1":  # .ci/run: there the filter must load
            pytest.fail(f"OCC_RX_SANDBOX_REQUIRED=1 but this system loads no seccomp filter: {why}")
        pytest.skip(f"this system loads no seccomp filter: {why}")


@needs_tools
def test_receiver_decodes_the_same_under_the_filter(loadable, capture, tmp_path):
    plain = subprocess.run(_receiver(capture), capture_output=True, text=True, timeout=600, env=_env(tmp_path))
    assert plain.returncode == 0, plain.stderr
    boxed = subprocess.run([sys.executable, str(HERE / "unit_sandbox.py"), "run", "--", *_receiver(capture)],
                           capture_output=True, text=True, timeout=600, env=_env(tmp_path))
    assert boxed.returncode == 0, boxed.stderr[-2000:]
    def packets(out: str) -> list[dict]:  # every key but the wall-clock "time" of publication
        return [{k: v for k, v in json.loads(x).items() if k != "time"} for x in out.splitlines() if x.strip()]

    assert len(packets(plain.stdout)) >= 2 and packets(boxed.stdout) == packets(plain.stdout)  # the same packets
    assert "Traceback" not in boxed.stderr


@needs_tools
def test_filter_really_applies(loadable, tmp_path):
    """The sandbox is not a no-op: a denied call fails with EPERM and a TCP socket with EAFNOSUPPORT."""
    code = ("import errno, os, socket\n"
            "try:\n    os.setpriority(os.PRIO_PROCESS, 0, 5)\nexcept PermissionError:\n    print('setpriority EPERM')\n"
            "try:\n    socket.socket(socket.AF_INET)\nexcept OSError as e:\n"
            "    print('inet', errno.errorcode[e.errno])\n"
            "socket.socket(socket.AF_UNIX).close(); print('unix ok')\n"
            "os.sched_setaffinity(0, os.sched_getaffinity(0)); print('affinity ok')\n")
    r = subprocess.run([sys.executable, str(HERE / "unit_sandbox.py"), "run", "--", sys.executable, "-c", code],
                       capture_output=True, text=True, timeout=60)
    assert r.stdout.split("\n")[:4] == ["setpriority EPERM", "inet EAFNOSUPPORT", "unix ok", "affinity ok"], r.stderr
