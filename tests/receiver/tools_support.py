"""Outside programs that some tests drive (mosquitto, direwolf's kissutil): found on PATH, or the
test is skipped, except under CI (``CI`` set), where a missing program is a failure so that a
broken install step in ``.ci/run`` cannot pass as a skip.  And the time limits of the tests that
wait for a subprocess, stretched on a slow machine (:func:`time_limit`)."""

from __future__ import annotations

import os
import shutil

import pytest

#: how many times slower than a PC this machine runs the tests: ``make aarch64-check`` sets
#: OCC_RX_TEST_SLOWDOWN (Python under qemu-user runs 10-20x slower); the limits of waits for a
#: subprocess stretch by it, what the tests assert does not change
SLOWDOWN = max(1.0, float(os.environ.get("OCC_RX_TEST_SLOWDOWN") or 1.0))


def time_limit(seconds: float) -> float:
    """``seconds``, the limit on this machine (a PC's limit times :data:`SLOWDOWN`)."""
    return seconds * SLOWDOWN


def need_program(name: str, package: str) -> str:
    path = shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/usr/bin/{name}") if os.path.exists(p)),
                                      None)
    if path:
        return path
    why = f"{name} is not installed (Debian package {package}: apt-get install -y {package})"
    if os.environ.get("CI"):
        pytest.fail(why)
    pytest.skip(why)
