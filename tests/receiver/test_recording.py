"""``--record`` under failure (issue 16, item 5): a disk that fills up during the recording (a real
2 MB tmpfs), a non-empty directory, ``--record-force``; the recording made replays."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from daemon_support import LogLines, SlowDecoder
from receiver.io.capture import CaptureWriter, open_capture
from receiver.service.config import ConfigError, resolve
from receiver.service.daemon import EXIT_OK, Daemon
from receiver.service.recording import MAX_FAILURES, recording_directory
from receiver.types import Frame, SceneInfo

N = 60


@pytest.fixture(scope="module")
def noisy(tmp_path_factory):
    """60 frames of 64 x 1080 noise: about 70 kB each as PNG (noise does not compress)."""
    d = tmp_path_factory.mktemp("noisy") / "cap"
    rng = np.random.default_rng(0)
    with CaptureWriter(d, SceneInfo(width=64, height=1080, channel="gray"), fmt="npy") as w:
        for i in range(N):
            w.write(Frame(image=rng.integers(0, 256, (1080, 64), dtype=np.uint8), index=i, timestamp_ns=i))
    return d


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_a_disk_that_fills_up_stops_the_recording_not_the_decoding(noisy, small_disk):
    rec = small_disk / "rec"
    dec = SlowDecoder()
    s = resolve({"replay": str(noisy), "record": str(rec), "record_columns": 0, "stats_interval": 3600.0,
                 "stdout": False})
    d = Daemon(s, decoder_factory=lambda scene, st: dec, sinks=[])
    with LogLines() as log:
        assert d.run() == EXIT_OK
    c = d.stats.snapshot()["counts"]
    assert dec.seen == list(range(N)) and c["frames_decoded"] == N  # decoding went on
    recorded = c["frames_recorded"]
    assert 10 <= recorded < N - MAX_FAILURES  # about 28 frames of 70 kB fit in 2 MB
    end_failed = log.count("capture.json could not be written at the end")
    assert c["record_errors"] == MAX_FAILURES + end_failed  # then recording stopped: no more attempts
    assert log.count(f"stopped after {MAX_FAILURES} failed writes in a row", "ERROR") == 1
    errors = [line for line in log.lines if line.startswith("ERROR")]
    assert len(errors) == 2 + end_failed  # the first failure, the stop, at most the final capture.json
    assert "No space left on device" in errors[0]
    # what was recorded replays: capture.json lists only frames that were written whole
    cap = open_capture(rec)
    assert 0 < len(cap) <= recorded
    for i in range(len(cap)):
        assert cap.read_frame(i).image.shape == (1080, 64)


def test_a_non_empty_directory_is_refused_unless_forced(tmp_path):
    d = tmp_path / "busy"
    d.mkdir()
    (d / "notes.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="the directory is not empty"):
        recording_directory(str(d))
    assert recording_directory(str(d), force=True) == d
    assert (d / "notes.txt").read_text() == "keep me" and sorted(p.name for p in d.iterdir()) == ["notes.txt"]


def test_record_force_writes_a_recording_that_replays(noisy, tmp_path):
    rec = tmp_path / "busy"
    rec.mkdir()
    (rec / "notes.txt").write_text("keep me")
    dec = SlowDecoder()
    s = resolve({"replay": str(noisy), "record": str(rec), "record_force": True, "record_columns": 16,
                 "stats_interval": 0.0, "stdout": False})
    assert Daemon(s, decoder_factory=lambda scene, st: dec, sinks=[]).run() == EXIT_OK
    meta = json.loads((rec / "capture.json").read_text())
    assert len(meta["frames"]) == N and meta["width"] == 16
    assert open_capture(rec).read_frame(N - 1).image.shape == (1080, 16)


def test_the_narrowest_recording_is_the_preprocessing_roi():
    from receiver.frontend.preprocess import PreprocessConfig
    from receiver.service.config import ROI_COLUMNS

    assert ROI_COLUMNS == PreprocessConfig().columns == 16
    with pytest.raises(ConfigError, match="record-columns must be 0 .whole frames. or 16 to 65535"):
        resolve({"record_columns": 15})
    assert resolve({"record_columns": 16}).record_columns == 16 and resolve({"record_columns": 0}).record_columns == 0
