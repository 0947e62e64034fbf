"""Raspberry Pi cameras through libcamera's Python binding, picamera2.

The stream is a video configuration with everything automatic switched off: fixed
``ExposureTime`` and ``AnalogueGain`` (``ExposureTimeMode``/``AnalogueGainMode`` = manual on
libcamera 0.5 and newer, ``AeEnable`` = False on older ones), ``AwbEnable`` = False, and
``FrameDurationLimits`` fixing the frame rate.  Frames come through ``capture_request()`` (with a
timeout, through ``wait(job, timeout)``) so that each one carries its own metadata: the
``ExposureTime`` the sensor really used (it rounds to whole rows) and the ``SensorTimestamp``.
Frames taken before the requested exposure has taken effect are discarded.

Two streams (docs/pi.md):

* ``main`` (processed by the ISP).  ``isp="clean"`` (default) switches off what smears the
  bands: ``Sharpness`` 0, ``NoiseReductionMode`` off, and, through the sensor's tuning file
  (``Picamera2.load_tuning_file`` / ``find_tuning_algo``, as picamera2's own
  ``stack_processed.py`` example does), no adaptive contrast (``ce_enable`` 0) and an sRGB tone
  curve, which the receiver then inverts exactly.  ``isp="default"`` leaves the ISP as it comes.
* ``raw`` (the sensor's Bayer data, linear): the packed format is unpacked to the green sites
  (:mod:`receiver.io.raw`), the black level comes from ``SensorBlackLevels``.

The lean frame path: a frame hands the decoder one plane without copying the frame.  The
processed stream's plane is a view of the green bytes in the request's own buffer
(``MappedArray``), and the raw stream's a :class:`~receiver.io.raw.GreenPlane` that unpacks
only the columns the preprocessing asks for; the request is released when the frame is no
longer referenced.  At most ``buffer_count - 3`` requests are held that way; beyond that (the
decoder lags) the plane is copied out and the request released at once, so libcamera never
runs out of buffers.

picamera2 is imported only when this backend is chosen (``apt install python3-picamera2``
on Raspberry Pi OS; a virtual environment needs ``--system-site-packages`` to see it).
"""

from __future__ import annotations

import importlib
import threading
from typing import Any
from dataclasses import replace

import numpy as np

from receiver.io import raw as rawfmt
from receiver.io.cameras.base import Camera, CameraError, CameraTimeout, CameraUnavailable
from receiver.io.isp import srgb_tone_curve
from receiver.types import PLANES, Frame, SceneInfo, plane_index

MANUAL = 1  # libcamera's ExposureTimeModeManual / AnalogueGainModeManual
STREAMS = ("main", "raw")
ISP_MODES = ("clean", "default")
# the planes of each main-stream format's buffer in memory order (receiver.types.Frame.colours; X: unused)
MAIN_COLOURS = {"XBGR8888": "RGBX", "XRGB8888": "BGRX", "RGB888": "BGR", "BGR888": "RGB"}

PICAMERA2_MISSING = (
    "the picamera2 camera backend needs the 'picamera2' Python module, which is not installed "
    "here. On Raspberry Pi OS: 'sudo apt install python3-picamera2' (and create the virtual "
    "environment with --system-site-packages so it is visible). For a USB camera use "
    "--camera v4l2; without a camera use --replay DIR."
)


def import_picamera2():
    """The picamera2 module, or CameraUnavailable with the install hint."""
    try:
        return importlib.import_module("picamera2")
    except ImportError as e:
        raise CameraUnavailable(f"{PICAMERA2_MISSING} ({e})") from e


def clean_tuning(module, sensor_model: str | None, warn) -> dict | None:
    """The sensor's tuning with adaptive contrast off and an sRGB tone curve; None if it cannot be had."""
    if not sensor_model:
        warn("picamera2: the camera reports no sensor model; keeping its default tone curve "
             "(decoded as sRGB, an approximation)")
        return None
    try:
        tuning = module.Picamera2.load_tuning_file(f"{sensor_model}.json")
        contrast = module.Picamera2.find_tuning_algo(tuning, "rpi.contrast")
    except Exception as e:  # no such file, an older picamera2, a tuning without rpi.contrast
        warn(f"picamera2: cannot set the tone curve through {sensor_model}.json ({e}); keeping the "
             f"camera's default (decoded as sRGB, an approximation)")
        return None
    contrast["ce_enable"] = 0
    contrast["gamma_curve"] = srgb_tone_curve()
    return tuning


class _HeldRequest:
    """A completed request kept while a frame made from its buffer is in use; released once it is not."""

    def __init__(self, request, owner: "Picamera2Camera") -> None:
        self.request = request
        self.owner = owner
        with owner._held_lock:
            owner._held += 1

    def __del__(self) -> None:
        try:
            self.request.release()
        except Exception:  # the camera was stopped or closed meanwhile: nothing to give back
            pass
        with self.owner._held_lock:
            self.owner._held -= 1


class _Keep:
    """Exposes an array's memory (``__array_interface__``) while holding the request it lives in."""

    def __init__(self, array: np.ndarray, holder: _HeldRequest) -> None:
        self.__array_interface__ = array.__array_interface__
        self._array = array
        self._holder = holder


def held_view(array: np.ndarray, holder: _HeldRequest) -> np.ndarray:
    """A plain ndarray over ``array``'s memory whose base keeps ``holder`` (so the request) alive:
    the request goes back to libcamera when this array and every view of it are gone."""
    return np.asarray(_Keep(array, holder))


class Picamera2Camera(Camera):
    """A CSI camera on the libcamera stack.

    Args:
        scene: the scene the daemon expects (size, fps, link timing, channel); the exposure the
            sensor reports replaces ``scene.link.exposure_us`` once streaming.
        gain: analogue gain.
        camera_num: which camera (0 = first).
        settle_frames: frames to wait for the exposure to take effect before giving up waiting
            (then frames are accepted with a warning; their reported exposure still travels).
        buffer_count: libcamera buffers (picamera2's video default, 6).
        stream: ``"main"`` (processed) or ``"raw"`` (Bayer, green sites, linear).
        raw_format: the raw stream's format (default: the sensor mode's, e.g. ``SRGGB10_CSI2P``).
        main_format: the processed stream's format (``XBGR8888`` or ``RGB888`` ...).
        isp: ``"clean"`` (no sharpening, denoise or adaptive contrast, sRGB tone curve) or ``"default"``.
        module: the picamera2 module to use (tests pass a stand-in); default imports it.
    """

    name = "picamera2"
    live = True

    def __init__(self, scene: SceneInfo, gain: float = 1.0, camera_num: int = 0,
                 settle_frames: int = 30, buffer_count: int = 6, module=None, stream: str = "main",
                 raw_format: str | None = None, main_format: str = "XBGR8888", isp: str = "clean") -> None:
        super().__init__()
        if stream not in STREAMS:
            raise CameraUnavailable(f"picamera2: unknown stream {stream!r} (main or raw)")
        if isp not in ISP_MODES:
            raise CameraUnavailable(f"picamera2: unknown ISP setting {isp!r} (clean or default)")
        if main_format not in MAIN_COLOURS:
            raise CameraUnavailable(f"picamera2: unknown main stream format {main_format!r} "
                                    f"({', '.join(MAIN_COLOURS)})")
        try:
            self.raw_format = rawfmt.parse_format(raw_format) if raw_format else None
        except rawfmt.RawFormatError as e:
            raise CameraUnavailable(f"picamera2: {e}") from None
        self.requested = scene
        self.gain = float(gain)
        self.camera_num = int(camera_num)
        self.settle_frames = int(settle_frames)
        self.buffer_count = max(3, int(buffer_count))
        self.stream = stream
        self.main_format = main_format
        self.isp = isp
        self._module = module
        self._cam = None
        self._scene = scene
        self._index = 0
        self._settled = False
        self._held = 0
        self._held_lock = threading.Lock()
        self.max_held = max(0, self.buffer_count - 3)
        self.copied = 0  # frames whose plane was copied out (the decoder lagged)
        self.discarded = 0
        self.controls: dict = {}
        self.tuned = False

    @property
    def scene(self) -> SceneInfo:
        return self._scene

    def expected_scene(self) -> SceneInfo | None:
        """The stream's scene as start() will set it; None for the raw stream without ``raw_format``
        (the sensor mode's format is known once the camera is open)."""
        if self.stream == "raw" and self.raw_format is None:
            return None
        return self._stream_scene(None)

    def build_controls(self, available: dict) -> dict:
        """The controls for a fixed exposure (and a clean ISP), given the camera's ``camera_controls``."""
        link = self.requested.link
        frame_us = int(round(1e6 / self.requested.fps))
        controls: dict = {
            "ExposureTime": int(round(link.exposure_us)),
            "AnalogueGain": self.gain,
            "AwbEnable": False,
            "FrameDurationLimits": (frame_us, frame_us),
        }
        if "ExposureTimeMode" in available:  # libcamera >= 0.5
            controls["ExposureTimeMode"] = MANUAL
            if "AnalogueGainMode" in available:
                controls["AnalogueGainMode"] = MANUAL
        else:
            controls["AeEnable"] = False
        if "NoiseReductionMode" in available:
            controls["NoiseReductionMode"] = 0  # no spatial or temporal denoise smearing the bands
        if self.isp == "clean" and self.stream == "main":
            controls["Sharpness"] = 0.0  # sharpening across rows rings at every chip edge
            controls["Contrast"] = 1.0  # the tone curve as set, not steepened
        unknown = [k for k in controls if available and k not in available]
        for k in unknown:
            self.warn(f"camera does not list control {k}; not setting it")
            controls.pop(k)
        if "ExposureTime" in available:
            lo, hi = available["ExposureTime"][0], available["ExposureTime"][1]
            if lo is not None and hi is not None and not lo <= controls["ExposureTime"] <= hi:
                raise CameraUnavailable(f"exposure {controls['ExposureTime']} us is outside the camera's "
                                        f"range {lo}..{hi} us")
        if frame_us < controls.get("ExposureTime", 0):
            raise CameraUnavailable(f"exposure {link.exposure_us} us does not fit in a frame at "
                                    f"{self.requested.fps} fps")
        return controls

    def _sensor_model(self, mod) -> str | None:
        try:
            info = mod.Picamera2.global_camera_info()
            return str(info[self.camera_num].get("Model")) if len(info) > self.camera_num else None
        except Exception:
            return None

    def _raw_config(self, cam, size) -> dict:
        fmt = self.raw_format
        if fmt is None:
            modes = getattr(cam, "sensor_modes", None) or []
            match = [m for m in modes if tuple(m.get("size", ())) == tuple(size)] or modes
            name = str(match[0]["format"]) if match else "SRGGB10_CSI2P"
            try:
                fmt = rawfmt.parse_format(name)
            except rawfmt.RawFormatError as e:
                raise CameraUnavailable(f"picamera2: the sensor's raw format: {e}") from None
            self.raw_format = fmt
        return {"format": fmt.name, "size": size}

    def start(self) -> None:
        mod = self._module or import_picamera2()
        tuning = None
        if self.isp == "clean" and self.stream == "main":
            tuning = clean_tuning(mod, self._sensor_model(mod), self.warn)
        self.tuned = tuning is not None
        try:
            cam = mod.Picamera2(self.camera_num, tuning=tuning) if tuning is not None else mod.Picamera2(self.camera_num)
        except (IndexError, RuntimeError, OSError) as e:
            raise CameraError(f"picamera2: cannot open camera {self.camera_num}: {e}") from e
        self._cam = cam
        size = (self.requested.width, self.requested.height)
        try:
            available = dict(getattr(cam, "camera_controls", {}) or {})
            self.controls = self.build_controls(available)
            kw = {}
            if self.stream == "raw":
                kw["raw"] = self._raw_config(cam, size)
                main = {"size": (640, 360), "format": self.main_format}  # required by picamera2; unread
            else:
                main = {"size": size, "format": self.main_format}
            config = cam.create_video_configuration(main=main, controls=dict(self.controls),
                                                    buffer_count=self.buffer_count, **kw)
            cam.configure(config)
            cam.set_controls(dict(self.controls))
            cam.start()
        except CameraUnavailable:
            self.stop()
            raise
        except Exception as e:  # libcamera raises RuntimeError and friends
            self.stop()
            raise CameraError(f"picamera2: cannot start the camera: {e}") from e
        self._settled = False
        self._index = 0
        self._scene = self._stream_scene(None)

    def _stream_scene(self, metadata: dict | None) -> SceneInfo:
        """What the frames of the chosen stream are: one plane, its transfer function and units."""
        req = self.requested
        if self.stream == "raw":
            fmt = self.raw_format
            assert fmt is not None  # set by start()
            if metadata and metadata.get("SensorBlackLevels"):
                black = rawfmt.black_level_from_metadata(metadata, fmt)
            else:
                black = self._scene.black_level if self._scene.bit_depth == fmt.bits else req.black_level
            return replace(req, width=req.width // 2, height=req.height, gamma=1.0, black_level=float(black),
                           bit_depth=fmt.bits, channel="gray", link=self._scene.link)
        # the main stream hands over its colour buffer (the preprocessor reads the configured plane, or another
        # where that one clips: receiver/frontend/planes.py), or the planes' mean for "gray"
        return replace(req, gamma="srgb", bit_depth=8, black_level=0.0, link=self._scene.link)

    def _exposure_taken(self, reported: float | None) -> bool:
        if reported is None:
            return True
        return abs(reported - self.requested.link.exposure_us) <= self.requested.link.row_period_us

    def _capture_request(self, timeout: float):
        """The next completed request, waiting at most ``timeout`` seconds.

        ``capture_request(wait=False)`` returns a job; ``Picamera2.wait(job, timeout)`` raises
        TimeoutError when no frame comes (a timed-out job is dropped with the camera, which the
        daemon then restarts).  Old picamera2 versions without ``wait`` block instead.
        """
        cam: Any = self._cam
        if hasattr(cam, "wait"):
            job = cam.capture_request(wait=False)
            return cam.wait(job, timeout=timeout)
        return cam.capture_request()

    def _plane(self, request):
        """The signal's plane from a request, and whether the request must now be released.

        Held (no copy) while few requests are held; copied out otherwise.
        """
        mod = self._module or import_picamera2()
        hold = self._held < self.max_held
        if self.stream == "raw":
            with mod.MappedArray(request, "raw") as m:
                buf = m.array
                if hold:
                    return rawfmt.GreenPlane(buf, self.raw_format, self.requested.width,
                                             keep=_HeldRequest(request, self)), False
                self.copied += 1
                return rawfmt.green_plane(buf, self.raw_format, self.requested.width), True
        channel = self.requested.channel
        with mod.MappedArray(request, "main") as m:
            img = m.array  # (h, w, 4) or (h, w, 3): the buffer itself
            if img is None or img.ndim != 3:
                raise CameraError(f"picamera2: the main stream gave an array of shape "
                                  f"{getattr(img, 'shape', None)}, not an {self.main_format} image")
            if channel == "gray":  # the mean of the colour planes; always a copy
                self.copied += 1
                rgb = img[..., [plane_index(MAIN_COLOURS[self.main_format], p) for p in PLANES]]
                return rgb.mean(axis=2, dtype=np.float32).astype(np.uint8), True
            # the colour buffer as it lies in memory (Frame.colours says its order): the preprocessor reads the
            # configured plane from it, or another one where that plane clips (receiver/frontend/planes.py)
            if hold:
                return held_view(img, _HeldRequest(request, self)), False
            self.copied += 1
            return np.array(img), True

    def read(self, timeout: float = 2.0) -> Frame:
        if self._cam is None:
            raise CameraError("picamera2: read() before start()")
        while True:
            try:
                request = self._capture_request(timeout)
            except TimeoutError as e:
                raise CameraTimeout(f"picamera2: no frame within {timeout} s") from e
            except Exception as e:
                raise CameraError(f"picamera2: capture failed: {e}") from e
            release = True
            try:
                try:
                    md = dict(request.get_metadata())
                except Exception as e:
                    raise CameraError(f"picamera2: cannot read the frame's metadata: {e}") from e
                exp = md.get("ExposureTime")
                if not self._settled:
                    if self._exposure_taken(exp):
                        self._settled = True
                    elif self.discarded + 1 >= self.settle_frames:
                        self.warn(f"the sensor still reports {exp} us after {self.settle_frames} frames "
                                  f"(requested {self.requested.link.exposure_us} us); using what it reports")
                        self._settled = True
                    else:
                        self.discarded += 1
                        continue
                    if self.stream == "raw":
                        self._scene = self._stream_scene(md)
                try:
                    image, release = self._plane(request)
                except (CameraError, CameraUnavailable):
                    raise
                except Exception as e:
                    raise CameraError(f"picamera2: cannot map the frame's buffer: {e}") from e
            finally:
                if release:
                    try:
                        request.release()
                    except Exception as e:
                        self.log.debug("picamera2: request release failed: %s", e)
            if exp is not None and abs(exp - self._scene.link.exposure_us) > 1e-6:
                self._scene = replace(self._scene, link=self._scene.link.with_exposure(float(exp)))
            frame = Frame(image=image, index=self._index, timestamp_ns=md.get("SensorTimestamp"),
                          exposure_us=None if exp is None else float(exp),
                          source=f"picamera2:{self.camera_num}", colours=MAIN_COLOURS[self.main_format])
            self._index += 1
            return frame

    def stop(self) -> None:
        cam, self._cam = self._cam, None
        if cam is None:
            return
        for method in ("stop", "close"):
            try:
                getattr(cam, method)()
            except Exception as e:
                self.log.debug("picamera2 %s failed: %s", method, e)
