"""One replay per camera table entry: a small occ-sim capture made with that entry's timing
(``occ-sim --camera-model``) decodes through ``occ-rx --replay`` with the default settings."""

from __future__ import annotations

import contextlib
import io
import json

import pytest

from receiver.phy.sensors import SENSORS
from receiver.service.cli import main as occ_rx
from receiver.tools import simulate
from receiver.tools.scoring import score_files


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_capture_at_this_camera_timing_decodes_by_default(name, tmp_path):
    mode = SENSORS[name]
    cap = tmp_path / "cap"
    # at 10-12 rows a chip an 18-bit packet spans ~700 rows: a frame holds at most one whole packet
    frames = 16 if 94.5 / mode.row_period_us > 9 else 8
    args = [str(cap), "-q", "-n", str(frames), "--camera-model", name, "--exposure-us", "300", "--data-bits", "18",
            "--snr-db", "25", "--source-rows", "0.05", "0.95", "--keep-columns", "32", "--seed", "5"]
    if mode.height > 1080:
        args += ["--crop-height", "1080"]  # the first 1080 rows of the mode: its row timing unchanged
    assert simulate.main(args) == 0
    meta = json.loads((cap / "capture.json").read_text())
    assert meta["camera_model"] == name and meta["row_period_us"] == pytest.approx(mode.row_period_us)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert occ_rx(["--replay", str(cap), "--log-level", "error"]) == 0
    (tmp_path / "out.jsonl").write_text(out.getvalue())
    s = score_files(cap, tmp_path / "out.jsonl")
    # 18 data bits a packet; the frames hold 4 to 24 whole packets depending on the row period
    assert s.bits >= 72, s.describe()
    assert s.errors == 0 and s.missed == 0 and s.false_packets == 0, f"{name}: {s.describe()}, missed {s.missed}"
