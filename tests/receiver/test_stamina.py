"""Fault injection into the daemon (issue 16): cameras that raise, hang, vanish and come back;
decoder errors, warnings, reloads and paced gaps.  Every test states its exact counts and the
exit status documented in docs/daemon.md (0 done or stopped, 1 failure, 2 bad settings/input).

The cameras are real ReplayCameras over real NPY captures with faults injected
(daemon_support.FaultyReplay); the decoder is a stand-in (SlowDecoder) where only the plumbing
is under test.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

import pytest

from daemon_support import FaultyReplay, LogLines, SlowDecoder, StalledReader, tiny_capture
from receiver.io.cameras.base import CameraError
from receiver.io.sinks import SerialSink
from receiver.service.config import resolve
from receiver.service.daemon import EXIT_FAILURE, EXIT_OK, Daemon
from receiver.service.stages import default_decoder_factory
from receiver.types import SceneInfo
from receiver.service.ratelimit import WarningLimiter, warning_kind
from receiver.service.sdnotify import Notifier

N = 40  # frames of the test capture


@pytest.fixture
def cap(tmp_path):
    return tiny_capture(tmp_path / "c", N, fps=100.0)


def _daemon(cap, faults, dec, notifier=None, **settings):
    values = {"replay": str(cap), "stats_interval": 0.0, "stdout": False, **settings}
    return Daemon(resolve(values), camera_factory=lambda st: FaultyReplay(st.replay, faults, pace=st.pace),
                  decoder_factory=lambda scene, st: dec, sinks=[], restart_backoff=(0.01, 0.04),
                  cli_values=values, notifier=notifier)


def _counts(d):
    """The counters, checked for the invariant: every frame read ends in exactly one outcome."""
    c = d.stats.snapshot()["counts"]
    assert c["frames_in"] == c["frames_decoded"] + c["decoder_errors"] + c["frames_dropped"] + c["frames_unprocessed"]
    return c


def test_camera_raising_runtime_os_and_camera_errors_is_restarted(cap):
    faults = {"read_errors": {5: RuntimeError("libcamera: request failed"), 12: OSError(5, "I/O error"),
                              13: CameraError("dequeue timeout")}}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec)
    with LogLines() as log:
        assert d.run() == EXIT_OK  # not 2: a camera fault is no settings error
    c = _counts(d)
    assert dec.seen == list(range(N))  # every frame once: the restarted replay goes on where it stopped
    assert faults["starts"] == 1 + 3 and c["camera_restarts"] == 3
    assert c["frames_in"] == c["frames_decoded"] == N
    assert log.count("restarting it", "WARNING") == 3 and log.count("camera replay restarted") == 3


def test_camera_missing_at_start_is_waited_for(cap, tmp_path):
    """Missing for 4 starts: one clear line, READY=1 with a 'waiting' status, then it streams."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify.sock"))
    sock.settimeout(5.0)
    faults = {"start_errors": 4}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec, notifier=Notifier({"NOTIFY_SOCKET": str(tmp_path / "notify.sock")}))
    d.restart_backoff = (0.2, 0.4)  # waits of 0.2, 0.4, 0.4, 0.4 s: the daemon's 0.5 s tick sees it missing
    try:
        with LogLines() as log:
            assert d.run() == EXIT_OK
        msgs = []
        while not msgs or msgs[-1] != "STOPPING=1":
            msgs.append(sock.recv(4096).decode())
    finally:
        sock.close()
    c = _counts(d)
    assert dec.seen == list(range(N)) and c["camera_restarts"] == 4 and faults["starts"] == 5
    assert log.count("does not start (OSError: [Errno 19] No such device); waiting for it") == 1
    assert log.count("still does not start") == 1  # the 3 later failures are one kind: one line
    assert log.count("is back") == 1
    assert msgs[0] == "READY=1\nSTATUS=waiting for camera replay"
    assert "STATUS=streaming from replay" in msgs


def test_camera_disappears_and_comes_back(cap):
    """Unplugged at read 7 (read fails, then 3 starts fail), plugged back: nothing lost, nothing twice."""
    faults = {"unplug": {7: 3}}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec)
    with LogLines() as log:
        assert d.run() == EXIT_OK
    c = _counts(d)
    assert dec.seen == list(range(N))
    assert c["camera_restarts"] == 1 + 3 and faults["starts"] == 1 + 4
    assert log.count("is back") == 1


def test_a_hanging_read_is_detected_and_the_camera_reopened(cap):
    """read() blocks at read 9 until the camera is stopped (as a stalled stream does): after the
    1 s stall timeout the daemon stops and reopens it, without systemd, and goes on."""
    faults = {"hang_at": 9}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec, stall_timeout=1.0)
    t0 = time.monotonic()
    with LogLines() as log:
        assert d.run() == EXIT_OK
    assert time.monotonic() - t0 < 10
    c = _counts(d)
    assert dec.seen == list(range(N))  # the new session resumed at the first frame not decoded
    assert c["camera_restarts"] == 1 and log.count("read() or start() hangs") == 1


def test_a_restart_that_hangs_is_detected_too(cap):
    """read 5 fails; the restart's start() then blocks until the camera is stopped: detected after
    the stall timeout, the camera is opened anew and the replay goes on where it was."""
    faults = {"read_errors": {5: OSError(5, "I/O error")}, "hang_start": 2}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec, stall_timeout=1.0)
    with LogLines() as log:
        assert d.run() == EXIT_OK
    c = _counts(d)
    assert dec.seen == list(range(N)) and faults["starts"] == 3
    assert log.count("read() or start() hangs") == 1 and c["camera_restarts"] == 1 + 1 + 1  # fault, hang, failed start


def test_a_read_that_never_returns_ends_with_status_1(cap):
    """read() ignores stop(): the daemon cannot recover in-process and exits 1 (systemd restarts it)."""
    faults = {"hang_at": 3, "hang_forever": True}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec, stall_timeout=1.0)
    t0 = time.monotonic()
    try:
        with LogLines() as log:
            assert d.run() == EXIT_FAILURE
    finally:
        faults["release"].set()  # let the stuck thread go at last
    assert time.monotonic() - t0 < 12  # 1 s stall + 5 s for the thread, not forever
    assert dec.seen == [0, 1, 2]
    assert log.count("still hangs after stop(); exiting with status 1") == 1


class Die(BaseException):
    """What no ``except Exception`` catches (a bug, a library's SystemExit)."""


def test_a_capture_thread_killed_by_a_base_exception_ends_with_status_1(cap):
    faults = {"read_errors": {4: Die("killed")}}
    dec = SlowDecoder()
    d = _daemon(cap, faults, dec)
    t0 = time.monotonic()
    with LogLines() as log:
        assert d.run() == EXIT_FAILURE
    assert time.monotonic() - t0 < 5  # no hang
    assert dec.seen == [0, 1, 2, 3] and log.count("capture thread died: Die: killed") == 2  # thread + daemon


def test_decoder_errors_are_counted_and_logged_once(cap):
    dec = SlowDecoder(fail=ValueError("shapes (3,) and (4,) not aligned"))
    d = _daemon(cap, {}, dec, stats_interval=3600.0)
    with LogLines() as log:
        assert d.run() == EXIT_OK
    c = _counts(d)
    assert c["decoder_errors"] == N and c["frames_decoded"] == 0
    assert log.count("decoding failed: ValueError", "ERROR") == 1
    rolled = [r for r in log.lines if "repeated warnings" in r]  # the roll-up at the end: how many were held back
    assert len(rolled) == 1 and f"{N - 1} x 'decoding failed: ValueError" in rolled[0]
    assert f"{N} failed to decode" in d.summary()


def test_warnings_one_line_per_kind(cap):
    """Each frame warns twice with numbers that change; two kinds: one line each, then one roll-up."""
    def warnings(frame):
        return [f"no lit source found in columns {frame.index}..{frame.index + 15}",
                f"{frame.index % 3 + 1} outlying row(s) repaired (hot or dead rows): [{frame.index}]"]

    dec = SlowDecoder(warnings=warnings)
    d = _daemon(cap, {}, dec, stats_interval=3600.0)
    with LogLines() as log:
        assert d.run() == EXIT_OK
    assert log.count("no lit source found", "WARNING") == 1 and log.count("frame 0: no lit source") == 1
    assert log.count("outlying row(s) repaired") == 1
    rolled = [r for r in log.lines if "repeated warnings" in r]
    assert len(rolled) == 1 and f"{N - 1} x 'no lit source found in columns #..#'" in rolled[0]
    assert d.stats["warnings"] == 2 * N and d.warnings.kinds() == 0


def test_warning_limiter_periods_and_memory_are_bounded():
    now = [0.0]
    with LogLines() as lines:
        lim = WarningLimiter(logging.getLogger("occ-rx"), interval=30.0, max_kinds=4, clock=lambda: now[0])
        for i in range(9000):  # 300 s at 30 fps, a new text every frame
            now[0] = i / 30
            lim.warn(f"frame {i}: frame {i}: no lit source found in columns {i % 90}..{i % 90 + 15}")
            lim.warn(f"text number {i} of a kind never seen {'x' * (i % 7)}")  # 7 kinds > max_kinds
    first_lines = [r for r in lines.lines if "no lit source" in r and "repeated" not in r]
    assert len(first_lines) == 10  # one per 30 s period
    assert lim.kinds() <= 4 + 1  # the kinds beyond max_kinds share one key
    assert warning_kind("frame 12: 3 rows hold NaN") == warning_kind("frame 7: 14 rows hold NaN")


def test_sighup_during_a_replay_resumes_without_duplicates(cap):
    holder = {}

    def reload_at_15(frame):
        if frame.index == 15 and not holder.get("done"):
            holder["done"] = True
            holder["d"].request_reload()

    dec = SlowDecoder(on_frame=reload_at_15)
    d = _daemon(cap, {}, dec)
    holder["d"] = d
    with LogLines() as log:
        assert d.run() == EXIT_OK
    c = _counts(d)
    assert dec.seen == list(range(N)) and c["packets"] == N  # frame 0 is not published twice
    assert log.count("reloaded settings") == 1


def test_pace_never_sleeps_over_a_timestamp_gap(tmp_path):
    ts = [0, 33_000_000, 3600 * 10**9, 3600 * 10**9 + 33_000_000]  # a recording paused for an hour
    cap = tiny_capture(tmp_path / "gap", 4, fps=30.0, timestamps_ns=ts)
    dec = SlowDecoder()
    cams = []

    def factory(st):
        cams.append(FaultyReplay(st.replay, {}, pace=True))
        return cams[-1]

    values = {"replay": str(cap), "pace": True, "stats_interval": 0.0, "stdout": False}
    d = Daemon(resolve(values), camera_factory=factory, decoder_factory=lambda scene, st: dec, sinks=[])
    t0 = time.monotonic()
    assert d.run() == EXIT_OK
    assert time.monotonic() - t0 < 4  # one capped wait of 1 s, not an hour
    assert dec.seen == [0, 1, 2, 3] and cams[0].gaps == 1
    assert "gap in the timestamps before frame 2" in cams[0].warnings[0]


def test_stop_while_frames_wait_counts_them(tmp_path):
    cap = tiny_capture(tmp_path / "c", 200, fps=1000.0)
    holder = {}

    def stop_at_20(frame):
        if frame.index == 20:
            holder["d"].request_stop()

    dec = SlowDecoder(on_frame=stop_at_20)
    values = {"replay": str(cap), "stats_interval": 0.0, "stdout": False, "frame_queue": 8}
    d = Daemon(resolve(values), decoder_factory=lambda scene, st: dec, sinks=[])
    holder["d"] = d
    assert d.run() == EXIT_OK
    c = _counts(d)
    assert c["frames_decoded"] == 21 and c["frames_unprocessed"] == c["frames_in"] - 21
    assert c["frames_unprocessed"] >= 1


def test_waiting_for_a_camera_ends_on_a_stop(cap):
    faults = {"start_errors": 10**6}  # never comes
    d = _daemon(cap, faults, SlowDecoder())
    d.restart_backoff = (0.05, 0.1)
    threading.Timer(1.0, d.request_stop).start()
    t0 = time.monotonic()
    assert d.run() == EXIT_OK
    assert time.monotonic() - t0 < 3 and faults["starts"] > 5


def test_packets_lost_at_exit_are_in_the_summary(cap):
    """The serial reader hangs for good: at exit the flush limit passes, every packet still queued is
    counted lost, and the summary (what the log says at exit) says so (it said 'dropped 0' before)."""
    reader = StalledReader()
    sink = SerialSink(reader.port, capacity=1000, write_timeout=60.0)
    try:
        sink.publish_bytes(b"x" * 300_000 + b"\n")  # fills the pty; the writer waits on it
        dec = SlowDecoder()
        d = Daemon(resolve({"replay": str(cap), "stats_interval": 0.0, "stdout": False, "flush_timeout": 0.3}),
                   decoder_factory=lambda scene, st: dec, sinks=[sink])
        assert d.run() == EXIT_OK
    finally:
        reader.close()
    assert sink.sent == 0 and sink.dropped == 0 and sink.lost_at_exit == N + 1
    assert f"lost at exit {N + 1}" in d.summary()


def test_sync_threshold_zero_is_honoured():
    s = resolve({"sync_threshold": 0.0, "equalizer": "none"})
    decoder = default_decoder_factory(SceneInfo(), s)
    assert decoder.decode_config.sync_threshold == 0.0  # was silently 0.5 (an `or`)


def test_a_camera_logs_each_warning_text_once(cap):
    camera = FaultyReplay(str(cap), {})
    with LogLines() as log:
        for _ in range(100):  # e.g. the same setting refused at each of 100 restarts
            camera.warn("cam: the camera did not take fps=30.0")
        camera.warn("cam: the camera did not take width=1920")
    assert log.count("did not take fps", "WARNING") == 1 and log.count("did not take width") == 1
    assert len(camera.warnings) == camera.MAX_WARNINGS  # the latest ones, bounded


def test_a_stop_works_while_the_first_start_hangs(cap):
    faults = {"hang_start": 1}  # blocks until stop(), which nobody calls on a camera still starting
    d = _daemon(cap, faults, SlowDecoder())
    threading.Timer(0.5, d.request_stop).start()
    t0 = time.monotonic()
    with LogLines() as log:
        assert d.run() == EXIT_OK
    assert time.monotonic() - t0 < 8  # 5 s grace for start(), then the daemon leaves it
    assert log.count("start() does not return; leaving it", "ERROR") == 1
