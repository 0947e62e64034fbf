"""The daemon's start-up: the decoder is built and warmed up before the camera streams (issue 13:
a paced run lost frames 1-7 while the model loaded), and the warm-up changes no output."""

from __future__ import annotations

import sys
import threading
from dataclasses import replace

import cv2
import numpy as np
import pytest

from daemon_support import LogLines, SlowDecoder, make_capture
from receiver.equalizers import models
from receiver.io.capture import open_capture
from receiver.io.cameras.v4l2 import V4l2Camera
from receiver.pipeline import FrameDecoder
from receiver.service.config import resolve
from receiver.phy.link import LinkParams
from receiver.service.daemon import Daemon, default_camera_factory

import picamera2_standin  # tests/picamera2_standin.py: the picamera2 STAND-IN


@pytest.fixture
def events(monkeypatch):
    """What happened, in order: onnxruntime sessions opened, their inferences, camera starts."""
    seen: list[str] = []
    load = models.load_onnx

    def recording_load(path, threads=1):
        model = load(path, threads)
        seen.append("session")
        run = model.run

        def recording_run(*a, **kw):
            seen.append("inference")
            return run(*a, **kw)

        model.run = recording_run
        return model

    monkeypatch.setattr(models, "load_onnx", recording_load)
    return seen


@pytest.fixture
def standin(monkeypatch, events):
    picamera2_standin.instances.clear()
    for name, value in (("feed", None), ("distinct_frames", 8), ("pace_fps", None), ("max_frames", None)):
        monkeypatch.setattr(picamera2_standin, name, value)
    monkeypatch.setitem(sys.modules, "picamera2", picamera2_standin)
    start = picamera2_standin.Picamera2.start

    def recording_start(self):
        events.append("camera start")
        start(self)

    monkeypatch.setattr(picamera2_standin.Picamera2, "start", recording_start)
    return picamera2_standin


def test_the_model_is_loaded_and_run_once_before_the_camera_starts(standin, events):
    """``occ-rx --camera picamera2`` with the default (auto) equalizer: the ONNX session exists and
    has run once before picamera2's start(); no session is opened once frames come.  At 312 us,
    where the shipped table has networks among auto's choices (at 444 us only mlse is validated)."""
    s = resolve({"camera": "picamera2", "stats_interval": 0.0, "stdout": False, "exposure_us": 312.0})
    d = Daemon(s, sinks=[])

    def stopper():  # 5 frames through the real backend and decoder, then stop
        while d.stats["frames_decoded"] < 5:
            threading.Event().wait(0.02)
        d.request_stop()

    threading.Thread(target=stopper, daemon=True).start()
    assert d.run() == 0
    assert "camera start" in events, events
    k = events.index("camera start")
    assert events[:k].count("session") >= 1 and events[:k].index("session") < events[:k].index("inference"), events
    assert "session" not in events[k:], events  # nothing loads while the camera streams
    assert events.count("camera start") == 1 and d.stats["frames_decoded"] >= 5


def test_a_scene_that_differs_after_start_rebuilds_the_decoder(tmp_path):
    """V4L2 expects the exposure in the driver's 100 us units (444 -> 400 us); a video file takes no
    exposure, so the started camera keeps 444 us and the decoder is built again for it."""
    video = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for i in range(3):
        vw.write(np.full((24, 32, 3), 40 * i, np.uint8))
    vw.release()
    s = resolve({"camera": "v4l2", "width": 32, "height": 24, "fps": 10.0, "exposure_us": 444.0,
                 "stats_interval": 0.0, "stdout": False, "frame_queue": 8})
    built: list[tuple[float, SlowDecoder]] = []

    def decoder_factory(scene, st):
        dec = SlowDecoder()
        built.append((scene.link.exposure_us, dec))
        return dec

    holder = {}

    def camera_factory(st):
        cam = V4l2Camera(default_camera_factory(st).requested, device=str(video),
                         capture_factory=lambda dev: cv2.VideoCapture(str(video)))
        holder["cam"] = cam
        return cam

    d = Daemon(s, camera_factory=camera_factory, decoder_factory=decoder_factory, sinks=[],
               restart_backoff=(0.05, 0.1))
    real_add = d.stats.add

    def add(name, n=1):  # the 3-frame file ends (a camera fault); stop at that first restart, once the
        real_add(name, n)  # decoding thread has taken the queued frames (it may lag the camera's thread)
        if name == "camera_restarts":
            import time

            end = time.monotonic() + 20.0
            while not (len(built) > 1 and built[-1][1].seen) and time.monotonic() < end:
                time.sleep(0.01)
            d.request_stop()

    d.stats.add = add
    with LogLines() as log:
        assert d.run() == 0
    assert [e for e, _ in built] == [400.0, 444.0]
    assert built[0][1].seen == [] and built[1][1].seen[:1] == [0]  # the frames go to the rebuilt one
    assert log.count("building the decoder again") == 1 and log.count("exposure_us 400.0 -> 444.0") == 1


def test_the_warm_up_changes_no_packet_and_leaves_nothing_to_load(tmp_path, events):
    """A real capture (4 frames, 25 dB, 312 us) decoded with auto, warmed up and not: the same
    packets, the same equalizer; after the warm-up the frames open no session."""
    cap = open_capture(make_capture(tmp_path / "cap", link=LinkParams(exposure_us=312.0)))
    frames = list(cap)

    def decode(warm: bool):
        dec = FrameDecoder(cap.scene)
        names = dec.warm_up() if warm else []
        before = len(events)
        results = [dec.decode(f) for f in frames]
        packets = [(p.frame, p.row, p.data_bits) for r in results for p in r.packets]
        return names, events[before:], packets, [r.equalizer for r in results]

    names, after_warm, warm_packets, warm_eq = decode(True)
    _, cold_events, cold_packets, cold_eq = decode(False)
    assert "mlse" in names and "cae1d-lite-int8" in names and "cae" in names  # auto's choices here, mlse too
    assert "session" not in after_warm and "session" in cold_events
    assert warm_packets == cold_packets and len(warm_packets) >= 12
    assert warm_eq == cold_eq and set(warm_eq) <= set(names)


def test_a_replay_and_picamera2_expect_what_start_sets(tmp_path, standin):
    """expected_scene() is the scene start() sets (else the decoder would be built twice)."""
    from receiver.io.cameras.replay import ReplayCamera
    from receiver.io.cameras.picamera2_backend import Picamera2Camera
    from receiver.service.config import resolve as res
    from receiver.service.stages import adjust_scene, live_scene

    st = res({"replay": str(make_capture(tmp_path / "cap", n_frames=1)), "exposure_us": 400.0})
    cam = ReplayCamera(st.replay, adjust=adjust_scene(st))
    expected = cam.expected_scene()
    cam.start()
    assert expected == cam.scene and expected.link.exposure_us == 400.0
    assert ReplayCamera(tmp_path / "missing").expected_scene() is None  # start() reports it
    scene = replace(live_scene(res({})), channel="green")
    for kw in ({"stream": "main"}, {"stream": "raw", "raw_format": "SRGGB10_CSI2P"}):
        cam = Picamera2Camera(scene, module=standin, **kw)
        expected = cam.expected_scene()
        cam.start()
        assert expected == cam.scene, kw
        cam.stop()
    assert Picamera2Camera(scene, module=standin, stream="raw").expected_scene() is None


def test_the_standin_sensor_streams_from_start(standin, monkeypatch):
    """The picamera2 stand-in's clock runs from start(), as libcamera's does: a reader that begins
    0.5 s late at 30 fps with 6 buffers finds frames lost (what the daemon's warm-up avoids)."""
    from receiver.io.cameras.picamera2_backend import Picamera2Camera
    from receiver.service.config import resolve as res
    from receiver.service.stages import live_scene

    monkeypatch.setattr(standin, "pace_fps", 30.0)
    cam = Picamera2Camera(replace(live_scene(res({})), channel="green"), module=standin, settle_frames=0)
    cam.start()
    threading.Event().wait(0.5)
    cam.read()
    cam.stop()
    sensor = standin.instances[-1]
    assert sensor.sensor_dropped >= 1 and sensor.lost_frames[0] == 0  # 15 frames due, 5 waiting buffers


def test_a_live_camera_calibrates_off_the_frame_path(tmp_path, standin):
    """The daemon on a live camera: the self-calibration measures on a worker thread (its first
    exposure scan would hold up the first frame for about 10 frame periods); on a replay in line, so
    that the output does not depend on timing."""
    from receiver.equalizers.calibration import BackgroundCalibration, ExposureCalibrator
    from receiver.service.stages import default_decoder_factory

    def run(settings, frames=None):
        built = []

        def factory(scene, st):
            built.append(default_decoder_factory(scene, st))
            return built[-1]

        d = Daemon(settings, decoder_factory=factory, sinks=[])
        if frames:
            standin.feed = lambda cam, name, k: standin.rgb_buffer(frames[k % len(frames)].image,
                                                                   cam.camera_config[name]["format"])
            standin.distinct_frames = len(frames)

            def stopper():  # 3 frames with the source decoded, then stop
                while d.stats["frames_decoded"] < 3:
                    threading.Event().wait(0.02)
                d.request_stop()

            threading.Thread(target=stopper, daemon=True).start()
        assert d.run() == 0
        return built[-1]

    cap = make_capture(tmp_path / "cap", n_frames=4)
    frames = list(open_capture(cap))
    rgb = [replace(f, image=np.repeat(f.image[..., None], 3, axis=2)) if f.image.ndim == 2 else f for f in frames]
    h, w = rgb[0].image.shape[:2]
    live = run(resolve({"camera": "picamera2", "width": w, "height": h, "stats_interval": 0.0, "stdout": False}), rgb)
    assert live.calibrate_in_background and isinstance(live._calibrator, BackgroundCalibration)
    replay = run(resolve({"replay": str(cap), "stats_interval": 0.0, "stdout": False}))
    assert not replay.calibrate_in_background and isinstance(replay._calibrator, ExposureCalibrator)
