"""A short soak (issue 16): 3,000 frames of a no-source stream through the real daemon and decoder.

The 100,000-frame runs are ``make soak`` (figures in docs/daemon.md, "Stamina"); this one checks
the same bounds on a shorter run: every frame decoded, RSS flat after the warm-up, at most one
log line per kind of warning per statistics interval, nothing left in the warning limiter.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

SOAK = Path(__file__).resolve().parents[2] / "benchmarks" / "soak.py"


def _soak_module():
    spec = importlib.util.spec_from_file_location("occ_rx_soak", SOAK)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["occ_rx_soak"] = mod
    spec.loader.exec_module(mod)
    return mod


def test_short_soak_of_a_dark_scene(tmp_path):
    soak = _soak_module()
    r = soak.soak("dark", frames=3000, warmup=1000, stats_interval=2.0, workdir=tmp_path)
    assert r["exit"] == 0 and r["frames_decoded"] == 3000 and r["warnings"] == 3000 and r["packets"] == 0
    assert soak.check(r) == []  # RSS spread <= 5 MB, <= 1 line per kind per interval
    worst = r["log_lines_per_kind_per_interval_max"]
    assert worst["no lit source found in columns #..#"] == 1
    # one warning line, one roll-up and one statistics line per interval, plus the start-up lines
    assert r["log_lines"] <= 3 * r["stats_intervals"] + 4
    assert r["warning_kinds_tracked_at_end"] == 0
