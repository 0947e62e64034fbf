"""Camera backends: picamera2 against a stand-in module, v4l2 against a real video file, replay."""

from __future__ import annotations

import sys

import cv2
import numpy as np
import pytest

from receiver.io.cameras.base import BadFrame, CameraError, CameraTimeout, CameraUnavailable, EndOfStream
from receiver.io.cameras.picamera2_backend import Picamera2Camera, import_picamera2
from receiver.io.cameras.replay import ReplayCamera
from receiver.io.cameras.v4l2 import V4l2Camera
from receiver.io.capture import CaptureWriter
from receiver.phy.link import LinkParams
from receiver.types import Frame, SceneInfo
from receiver.frontend.preprocess import select_plane

import picamera2_standin  # tests/picamera2_standin.py (pytest puts tests/ on sys.path)


@pytest.fixture
def standin(monkeypatch):
    picamera2_standin.instances.clear()
    monkeypatch.setattr(picamera2_standin, "NEW_CONTROLS", True)
    for name, value in (("feed", None), ("distinct_frames", 8), ("pace_fps", None), ("max_frames", None)):
        monkeypatch.setattr(picamera2_standin, name, value)  # whatever another test (or the bench) left
    monkeypatch.setitem(sys.modules, "picamera2", picamera2_standin)
    return picamera2_standin


def test_picamera2_missing_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "picamera2", None)  # makes the import fail
    with pytest.raises(CameraUnavailable, match="apt install python3-picamera2"):
        import_picamera2()
    cam = Picamera2Camera(SceneInfo(width=64, height=48))
    with pytest.raises(CameraUnavailable, match="--camera v4l2"):
        cam.start()


def test_picamera2_is_imported_only_when_chosen(tmp_path):
    import subprocess

    (tmp_path / "picamera2.py").write_text("raise SystemExit('picamera2 was imported')\n")
    code = (
        "import receiver.service.cli, receiver.service.daemon, receiver.io.cameras.picamera2_backend as pb\n"
        "from receiver.service.config import resolve\n"
        "from receiver.service.daemon import default_camera_factory\n"
        "default_camera_factory(resolve({'camera': 'v4l2'}))\n"
        "cam = default_camera_factory(resolve({'camera': 'picamera2'}))\n"
        "print('not imported')\n"
        "cam.start()\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**__import__("os").environ, "PYTHONPATH": str(tmp_path)})
    assert r.stdout.strip() == "not imported", r.stderr
    assert "picamera2 was imported" in r.stderr  # start() is where it is imported


@pytest.mark.parametrize("new_controls", [True, False])
def test_picamera2_controls_fixed_exposure(standin, monkeypatch, new_controls):
    monkeypatch.setattr(standin, "NEW_CONTROLS", new_controls)
    scene = SceneInfo(link=LinkParams(exposure_us=444.0), width=64, height=48, fps=30.0)
    cam = Picamera2Camera(scene, gain=2.0)
    cam.start()
    pc = standin.instances[-1]
    assert pc.configs[0]["main"] == {"size": (64, 48), "format": "XBGR8888"}
    ctl = pc.controls_log[-1]
    assert ctl["ExposureTime"] == 444 and ctl["AnalogueGain"] == 2.0
    assert ctl["AwbEnable"] is False
    assert ctl["FrameDurationLimits"] == (33333, 33333)
    if new_controls:
        assert ctl["ExposureTimeMode"] == 1 and ctl["AnalogueGainMode"] == 1 and "AeEnable" not in ctl
    else:
        assert ctl["AeEnable"] is False and "ExposureTimeMode" not in ctl

    assert ctl["Sharpness"] == 0.0 and ctl["NoiseReductionMode"] == 0 and ctl["Contrast"] == 1.0
    # the tuning handed to Picamera2: adaptive contrast off, an sRGB tone curve
    contrast = standin.Picamera2.find_tuning_algo(pc.tuning, "rpi.contrast")
    assert contrast["ce_enable"] == 0
    curve = np.array(contrast["gamma_curve"], float).reshape(-1, 2) / 65535
    assert cam.tuned and curve[0].tolist() == [0, 0] and curve[-1].tolist() == [1, 1]
    from receiver.phy.gamma import encode_gamma
    assert np.allclose(curve[:, 1], encode_gamma(curve[:, 0], "srgb"), atol=1e-4)

    frames = [cam.read() for _ in range(3)]
    # the first frames still had the old (auto) exposure and were discarded
    assert cam.discarded == standin.LATENCY_FRAMES
    rounded = round(444 / standin.ROW_PERIOD_US) * standin.ROW_PERIOD_US
    for i, f in enumerate(frames):
        assert f.index == i
        assert f.exposure_us == round(rounded)  # what the sensor used (libcamera: whole us), not what was asked
        assert f.timestamp_ns == 1_000_000_000 + (standin.LATENCY_FRAMES + i) * 33_333_333
        # the colour buffer as it lies in memory (XBGR8888: R, G, B, X), the green plane read from it by its order
        assert f.image.shape == (48, 64, 4) and f.colours == "RGBX"
        green = select_plane(f.image, cam.scene.channel, f.colours)
        assert (green == ((standin.LATENCY_FRAMES + i) * 7) % 256).all()  # green, not red (200) or blue (10)
        assert (select_plane(f.image, "red", f.colours) == 200).all() and (f.rgb()[..., 2] == 10).all()
    assert cam.scene.link.exposure_us == round(rounded)
    assert cam.scene.channel == "green" and cam.scene.gamma == "srgb"
    assert pc.released == pc.handed_out - 3  # the frames still referenced hold their requests
    del frames, f, green
    assert pc.released == pc.handed_out  # every request went back to libcamera once its frame was gone
    cam.stop()
    assert pc.closed and not pc.started


def test_picamera2_stall_is_a_camera_timeout(standin):
    cam = Picamera2Camera(SceneInfo(width=16, height=8), settle_frames=1)
    cam.start()
    pc = standin.instances[-1]
    cam.read(timeout=0.5)
    pc.stall_after = pc.frame  # the sensor stops delivering
    with pytest.raises(CameraTimeout, match="no frame within 0.5 s"):
        cam.read(timeout=0.5)
    assert pc.timeouts and set(pc.timeouts) == {0.5}
    assert pc.released == pc.handed_out


def test_picamera2_exposure_out_of_range_is_refused(standin):
    cam = Picamera2Camera(SceneInfo(link=LinkParams(exposure_us=40000.0), width=64, height=48, fps=30.0))
    with pytest.raises(CameraUnavailable, match="does not fit in a frame"):
        cam.start()


def _write_video(path, frames, fps=10.0):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


@pytest.fixture
def video(tmp_path):
    frames = []
    for i in range(5):
        img = np.zeros((48, 64, 3), np.uint8)
        img[:, 20:36, 1] = 40 + 40 * i  # a green band whose level says the frame number
        img[:, 20:36, 2] = 10
        frames.append(img)
    path = tmp_path / "cam.avi"
    _write_video(path, frames)
    return path, frames


def test_v4l2_backend_on_a_video_file(video):
    path, written = video
    scene = SceneInfo(link=LinkParams(exposure_us=444.0), width=64, height=48, fps=10.0)
    cam = V4l2Camera(scene, device=str(path), capture_factory=lambda dev: cv2.VideoCapture(dev))
    cam.start()
    # a file takes none of the camera settings: each one that did not take is named
    text = "\n".join(cam.warnings)
    for name in ("auto_exposure", "exposure=444 us"):
        assert name in text
    assert set(cam.readback) >= {"FOURCC", "width", "height", "fps", "auto_exposure", "exposure"}
    got = []
    with pytest.raises(CameraError, match="no frame"):
        while True:
            got.append(cam.read())
    assert len(got) == len(written)
    for i, f in enumerate(got):
        # OpenCV's B, G, R frame as it is, the green plane read from it by its order
        assert f.index == i and f.image.shape == (48, 64, 3) and f.colours == "BGR"
        g = select_plane(f.image, "green", f.colours)[:, 20:36].mean()  # the green plane (red is 10 there, blue 0)
        assert abs(f.rgb()[:, 20:36, 0].mean() - 10) < 6  # red
        assert abs(g - (40 + 40 * i)) < 6, (i, g)
    cam.stop()


def test_v4l2_settings_order_and_readback():
    calls = []

    class RecordingCapture:  # a cv2.VideoCapture-shaped object that takes every setting
        def __init__(self):
            self.props = {}

        def isOpened(self):
            return True

        def set(self, prop, value):
            calls.append(prop)
            self.props[prop] = value
            return True

        def get(self, prop):
            if prop == cv2.CAP_PROP_EXPOSURE:
                return 4.0  # the driver rounded 4.44 to 4 (400 us)
            return self.props.get(prop, 0.0)

        def release(self):
            pass

    cam = V4l2Camera(SceneInfo(link=LinkParams(exposure_us=444.0)), capture_factory=lambda d: RecordingCapture())
    cam.start()
    assert calls.index(cv2.CAP_PROP_FOURCC) < calls.index(cv2.CAP_PROP_FRAME_WIDTH)
    assert calls.index(cv2.CAP_PROP_AUTO_EXPOSURE) < calls.index(cv2.CAP_PROP_EXPOSURE)
    assert cam.warnings == []  # 4 vs 4.44 units is within rounding
    assert cam.scene.link.exposure_us == pytest.approx(400.0)  # the exposure it really uses
    assert cam.readback["buffersize"] == 1.0 and calls.index(cv2.CAP_PROP_BUFFERSIZE) > calls.index(cv2.CAP_PROP_FPS)
    assert cv2.CAP_PROP_GAIN not in calls  # no gain asked for: the camera's stays


def test_v4l2_gain_and_applied_exposure_are_read_back(caplog):
    class Driver:
        def __init__(self):
            self.props = {}

        def isOpened(self):
            return True

        def set(self, prop, value):
            self.props[prop] = value
            return True

        def get(self, prop):
            if prop == cv2.CAP_PROP_EXPOSURE:
                return 4.0
            if prop == cv2.CAP_PROP_GAIN:
                return 3.0  # the driver has gain steps
            return self.props.get(prop, 0.0)

        def release(self):
            pass

    cam = V4l2Camera(SceneInfo(link=LinkParams(exposure_us=444.0)), capture_factory=lambda d: Driver(), gain=8.0)
    cam.log.addHandler(caplog.handler)  # whatever other tests did to the occ-rx loggers' propagation
    cam.log.setLevel("INFO")
    try:
        cam.start()
    finally:
        cam.log.removeHandler(caplog.handler)
        cam.log.setLevel("NOTSET")
    assert cam.readback["gain"] == 3.0
    assert any("gain=8.0" in w for w in cam.warnings)
    assert "444 us requested, 400 us applied" in caplog.text


def test_v4l2_missing_device_is_a_camera_error(tmp_path):
    cam = V4l2Camera(SceneInfo(), device=str(tmp_path / "nope.avi"), capture_factory=lambda d: cv2.VideoCapture(d))
    with pytest.raises(CameraError, match="cannot open"):
        cam.start()


def test_v4l2_device_that_does_not_exist_is_a_settings_error():
    cam = V4l2Camera(SceneInfo(), device="/dev/video97")  # the real V4L2 factory
    with pytest.raises(CameraUnavailable, match="/dev/video97 does not exist"):
        cam.start()


def test_replay_reports_bad_frame_and_goes_on(tmp_path):
    scene = SceneInfo(width=8, height=6, channel="gray")
    with CaptureWriter(tmp_path, scene, fmt="npy") as w:
        for i in range(3):
            w.write(Frame(image=np.full((6, 8), i, np.uint8), index=i, timestamp_ns=i * 100))
    (tmp_path / "frame_000001.npy").write_bytes(b"not a numpy file")
    cam = ReplayCamera(tmp_path)
    cam.start()
    assert cam.read().index == 0
    with pytest.raises(BadFrame, match="frame_000001.npy"):
        cam.read()
    assert cam.read().index == 2
    with pytest.raises(EndOfStream):
        cam.read()


def test_replay_missing_directory_is_unavailable(tmp_path):
    with pytest.raises(CameraUnavailable, match="nope"):
        ReplayCamera(tmp_path / "nope").start()


def test_v4l2_device_names_become_indices(tmp_path):
    from receiver.io.cameras.v4l2 import device_index

    assert device_index("/dev/video2") == 2 and device_index("3") == 3
    link = tmp_path / "usb-cam"
    link.symlink_to("/dev/video7")
    assert device_index(str(link)) == 7
    assert device_index(str(tmp_path / "x.avi")) == str(tmp_path / "x.avi")


# ---------------------------------------------------------------- picamera2: the lean frame path and raw
def _sim_frames(n=4, columns=64):
    from receiver.tools.simulate import SimConfig, simulate_frames

    cfg = SimConfig(link=LinkParams(exposure_us=444.0), snr_db=20.0, source_rows=(0.03, 0.97), seed=11)
    cfg = cfg.keep_columns(columns)
    return cfg, [f for f, _ in simulate_frames(cfg, n)]


@pytest.fixture
def fed(standin):
    """``fed(frames)``: the stand-in's buffers hold these frames (in its main stream's layout)."""

    def install(frames):
        standin.feed = lambda cam, name, k: standin.rgb_buffer(frames[k % len(frames)].image,
                                                                cam.camera_config[name]["format"])
        standin.distinct_frames = len(frames)

    yield install
    standin.feed = None


def test_picamera2_main_stream_hands_a_view_of_its_buffer(standin, fed):
    """The plane is the green bytes of the request's own buffer: no copy until the decoder lags."""
    cfg, frames = _sim_frames()
    fed(frames)
    cam = Picamera2Camera(cfg.scene(), buffer_count=5)  # hold at most 2 requests
    cam.start()
    pc = standin.instances[-1]
    assert pc.camera_config["main"]["format"] == "XBGR8888"
    f1 = cam.read()
    k = pc.frame - 1
    buf = pc._pool[k % 4]["main"]
    assert np.shares_memory(f1.image, buf)  # zero copy
    assert np.array_equal(f1.rgb(), frames[k % 4].image)  # the planes, R G B X order undone
    f2 = cam.read()
    assert np.shares_memory(f2.image, pc._pool[(pc.frame - 1) % 4]["main"])
    f3 = cam.read()  # two requests held: this one is copied and released at once
    assert not np.shares_memory(f3.image, pc._pool[(pc.frame - 1) % 4]["main"]) and cam.copied == 1
    assert np.array_equal(f3.rgb(), frames[(pc.frame - 1) % 4].image)
    assert pc.released == pc.handed_out - 2
    view = select_plane(f1.image, "green", f1.colours)[:, 10:26]  # a view of a held buffer keeps its request too
    del f1
    assert pc.released == pc.handed_out - 2
    del view, f2
    assert pc.released == pc.handed_out
    cam.stop()


def test_standin_copies_as_picamera2_does(standin, fed):
    """make_array / capture_array / make_buffer are copies; MappedArray is the buffer itself."""
    cfg, frames = _sim_frames(1)
    fed(frames)
    pc = standin.Picamera2()
    pc.configure(pc.create_video_configuration(main={"size": (64, 1080), "format": "RGB888"}))
    pc.start()
    req = pc.capture_request()
    buf = req.buffers["main"]
    arr = req.make_array("main")
    assert arr.shape == (1080, 64, 3) and not np.shares_memory(arr, buf)
    assert np.array_equal(arr[..., ::-1], frames[0].image)  # RGB888 is B, G, R in memory
    assert req.make_buffer("main").ndim == 1 and not np.shares_memory(req.make_buffer("main"), buf)
    with standin.MappedArray(req, "main") as m:
        assert np.shares_memory(m.array, buf)
    req.release()
    with pytest.raises(RuntimeError, match="after release"):
        req.make_array("main")
    full = pc.capture_array()
    assert np.array_equal(full, arr) and pc.released == pc.handed_out


def test_picamera2_rgb888_planes_in_their_order(standin, fed):
    cfg, frames = _sim_frames(1)
    fed(frames)
    cam = Picamera2Camera(cfg.scene(), main_format="RGB888")
    cam.start()
    f = cam.read()
    assert f.colours == "BGR"  # RGB888 is B, G, R in memory
    assert np.array_equal(select_plane(f.image, "green", f.colours), frames[0].image[..., 1])
    assert np.array_equal(select_plane(f.image, "red", f.colours), frames[0].image[..., 0])
    cam.stop()


def test_picamera2_raw_stream_decodes(standin):
    """The raw stream: SRGGB10_CSI2P buffers, the green sites, the black level from SensorBlackLevels."""
    from receiver.io import raw
    from receiver.pipeline import FrameDecoder
    from receiver.tools.simulate import _bayer_sim, render_raw

    cfg, _ = _sim_frames(1)
    fmt = raw.parse_format("SRGGB10_CSI2P")
    sim = _bayer_sim(cfg, fmt)
    truth = [sim.truth_packets(k) for k in range(12)]
    standin.feed = lambda cam, name, k: render_raw(sim, k, fmt, 64) if name == "raw" else \
        standin.rgb_buffer(np.zeros((360, 640, 3), np.uint8), "XBGR8888")
    standin.distinct_frames = 12
    try:
        cam = Picamera2Camera(cfg.scene(), stream="raw")
        cam.start()
        pc = standin.instances[-1]
        assert pc.configs[0]["raw"] == {"format": "SRGGB10_CSI2P", "size": (64, 1080)}
        frames = []
        for _ in range(12):
            f = cam.read()
            assert isinstance(f.image, raw.GreenPlane) and f.image.shape == (1080, 32)
            frames.append((pc.frame - 1, np.asarray(f.image)))  # unpacked copy: the request goes back
        scene = cam.scene
        assert scene.black_level == 64.0 and scene.bit_depth == 10 and scene.gamma == 1.0 and scene.width == 32
        dec = FrameDecoder(scene)
        decoded, want = 0, 0
        for k, img in frames:
            got = {p.data_bits for p in dec.decode(Frame(image=img, index=k, exposure_us=435.0)).packets}
            want += len(truth[k % 12])
            decoded += sum(t["data_bits"] in got for t in truth[k % 12])
        assert want >= 5 and decoded == want  # every packet wholly inside the lit rows (20 dB)
        del f  # the last frame read still held its request
        assert pc.released == pc.handed_out
        cam.stop()
    finally:
        standin.feed = None


def test_picamera2_raw_format_errors_are_one_line(standin):
    with pytest.raises(CameraUnavailable, match="unknown raw format 'SRGGB14_CSI2P'") as e:
        Picamera2Camera(SceneInfo(width=64, height=48), stream="raw", raw_format="SRGGB14_CSI2P")
    assert "\n" not in str(e.value)
    monkey_modes = [{"format": "BGGR_PISP_COMP1", "size": (64, 48)}]
    cam = Picamera2Camera(SceneInfo(width=64, height=48), stream="raw")
    orig = standin.Picamera2.__init__

    def init(self, *a, **k):
        orig(self, *a, **k)
        self.sensor_modes = monkey_modes

    standin.Picamera2.__init__ = init
    try:
        with pytest.raises(CameraUnavailable, match="PISP_COMP1.*SRGGB16"):
            cam.start()
    finally:
        standin.Picamera2.__init__ = orig


@pytest.mark.parametrize("fault", ["metadata", "buffer"])
def test_picamera2_metadata_and_buffer_failures_are_camera_errors(standin, fault):
    cam = Picamera2Camera(SceneInfo(width=16, height=8), settle_frames=1)
    cam.start()
    pc = standin.instances[-1]
    cam.read()
    pc.fail_on = fault
    with pytest.raises(CameraError, match="metadata" if fault == "metadata" else "map the frame's buffer"):
        cam.read()
    assert pc.released == pc.handed_out  # the failed request was released too
    cam.stop()


def test_v4l2_gray_is_its_green_plane(video):
    """``--channel gray`` on V4L2: one plane, the green one (no per-frame mean of three planes)."""
    path, written = video
    scene = SceneInfo(link=LinkParams(exposure_us=444.0), width=64, height=48, fps=10.0, channel="gray")
    cam = V4l2Camera(scene, device=str(path), capture_factory=lambda dev: cv2.VideoCapture(dev))
    cam.start()
    f = cam.read()
    assert f.image.shape == (48, 64)
    assert abs(f.image[:, 20:36].mean() - 40) < 6  # the first frame's green band
    cam.stop()
