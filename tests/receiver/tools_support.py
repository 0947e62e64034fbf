"""Outside programs that some tests drive (mosquitto, direwolf's kissutil): found on PATH, or the
test is skipped, except under CI (``CI`` set), where a missing program is a failure so that a
broken install step in ``.ci/run`` cannot pass as a skip."""

from __future__ import annotations

import os
import shutil

import pytest


def need_program(name: str, package: str) -> str:
    path = shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/usr/bin/{name}") if os.path.exists(p)),
                                      None)
    if path:
        return path
    why = f"{name} is not installed (Debian package {package}: apt-get install -y {package})"
    if os.environ.get("CI"):
        pytest.fail(why)
    pytest.skip(why)
