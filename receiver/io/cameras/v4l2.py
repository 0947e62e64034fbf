"""USB (UVC) rolling-shutter cameras through OpenCV's V4L2 backend.

Settings go in the order V4L2 drivers need: pixel format (FOURCC) before frame size, then
the frame rate, then manual exposure (``CAP_PROP_AUTO_EXPOSURE`` = 1 means manual on V4L2;
``CAP_PROP_EXPOSURE`` is in units of 100 µs), gain, and one driver buffer
(``CAP_PROP_BUFFERSIZE`` = 1, so a frame is never older than the last one read).  Every setting
is read back and a warning names each one the camera did not take.  The exposure the driver
applied (UVC: whole 100 µs steps, so 444 µs becomes 400 µs) is logged and is the exposure the
frames carry, so decoding and the choice of model use it.  Frames carry the driver's buffer
timestamp (``CAP_PROP_POS_MSEC``) where the driver gives one, else the time they were read.

The decoder gets OpenCV's B, G, R frame as it is (``Frame.colours`` "BGR", no conversion) and reads the
plane ``scene.channel`` names from it (green by default), or another where that one clips
(receiver/frontend/planes.py); for ``gray`` it gets the green plane.

A Raspberry Pi CSI camera on the libcamera stack is not a plain V4L2 capture device: use
the picamera2 backend for it.
"""

from __future__ import annotations

import os
import re
import time
from dataclasses import replace
from typing import Callable

import cv2
import numpy as np

from receiver.types import PLANES, Frame, SceneInfo, plane_index
from receiver.io.cameras.base import Camera, CameraError, CameraTimeout, CameraUnavailable

V4L2_AUTO_EXPOSURE_MANUAL = 1  # V4L2_EXPOSURE_MANUAL through OpenCV's CAP_PROP_AUTO_EXPOSURE
EXPOSURE_UNIT_US = 100.0  # CAP_PROP_EXPOSURE on V4L2: exposure_time_absolute, 100 µs units


def device_index(device: str | int) -> str | int:
    """``/dev/videoN`` (or a symlink to it, e.g. ``/dev/v4l/by-id/...``) as the index N, which
    every OpenCV build's V4L2 backend opens (not all of them open devices by name)."""
    if isinstance(device, int) or device.isdigit():
        return int(device)
    m = re.fullmatch(r"/dev/video(\d+)", os.path.realpath(device))
    return int(m.group(1)) if m else device


def open_v4l2(device: str | int) -> cv2.VideoCapture:
    return cv2.VideoCapture(device_index(device), cv2.CAP_V4L2)


def capture_is_device(device: str | int, factory) -> bool:
    """Whether ``device`` names a device node that the default factory opens (a path under /dev)."""
    return factory is open_v4l2 and isinstance(device, str) and device.startswith("/dev/")


class V4l2Camera(Camera):
    """Args:
        scene: expected size, fps, link timing (exposure requested from ``scene.link``).
        device: ``/dev/video0`` or an index.
        fourcc: pixel format, e.g. ``"MJPG"`` or ``"YUYV"``.
        capture_factory: ``factory(device) -> cv2.VideoCapture`` (default: the V4L2 backend;
            tests open a video file through OpenCV instead).
    """

    name = "v4l2"
    live = True

    def __init__(self, scene: SceneInfo, device: str | int = "/dev/video0", fourcc: str = "MJPG",
                 capture_factory: Callable[[str | int], cv2.VideoCapture] | None = None,
                 gain: float | None = None) -> None:
        super().__init__()
        if len(fourcc) != 4:
            raise CameraUnavailable(f"FOURCC must be four characters, got {fourcc!r}")
        self.requested = scene
        self.device = device
        self.fourcc = fourcc
        self._factory = capture_factory or open_v4l2
        self._cap: cv2.VideoCapture | None = None
        self._scene = scene
        self._index = 0
        self.readback: dict[str, float] = {}
        self.exposure_us: float | None = None
        self.gain = gain
        self._driver_clock = False

    @property
    def scene(self) -> SceneInfo:
        return self._scene

    def expected_scene(self) -> SceneInfo | None:
        """The requested scene with the exposure in the driver's 100 us units (start() reads back what
        the driver really applied)."""
        units = round(self.requested.link.exposure_us / EXPOSURE_UNIT_US)
        if units <= 0:
            return self.requested
        return replace(self.requested, link=self.requested.link.with_exposure(units * EXPOSURE_UNIT_US))

    def _set(self, prop: int, name: str, value: float, tolerance: float = 0.5, show=None) -> float:
        cap = self._cap
        assert cap is not None
        accepted = cap.set(prop, value)
        got = cap.get(prop)
        self.readback[name] = got
        if not accepted or abs(got - value) > tolerance:
            shown = show(got) if show else got
            want = show(value) if show else value
            self.warn(f"{self.device}: the camera did not take {name}={want} (reads back {shown}"
                      f"{'' if accepted else ', set() refused'})")
        return got

    def start(self) -> None:
        if capture_is_device(self.device, self._factory) and not os.path.exists(str(self.device)):
            raise CameraUnavailable(f"V4L2 device {self.device} does not exist (is the camera plugged in? "
                                    f"'ls /dev/video*' lists the devices; set --device)")
        try:
            cap = self._factory(self.device)
        except Exception as e:
            raise CameraError(f"{self.device}: cannot open: {e}") from e
        if cap is None or not cap.isOpened():
            raise CameraError(f"{self.device}: cannot open the V4L2 device (missing, busy, or not a "
                              f"capture device; a Pi CSI camera needs --camera picamera2)")
        self._cap = cap
        req = self.requested
        fourcc_code = cv2.VideoWriter.fourcc(*self.fourcc)
        self._set(cv2.CAP_PROP_FOURCC, "FOURCC", float(fourcc_code), tolerance=0.0,
                  show=lambda v: int(v).to_bytes(4, "little").decode("latin-1", "replace"))
        self._set(cv2.CAP_PROP_FRAME_WIDTH, "width", float(req.width))
        self._set(cv2.CAP_PROP_FRAME_HEIGHT, "height", float(req.height))
        self._set(cv2.CAP_PROP_FPS, "fps", float(req.fps), tolerance=0.05 * req.fps)
        self._set(cv2.CAP_PROP_AUTO_EXPOSURE, "auto_exposure", float(V4L2_AUTO_EXPOSURE_MANUAL), tolerance=0.0)
        units = req.link.exposure_us / EXPOSURE_UNIT_US
        got_units = self._set(cv2.CAP_PROP_EXPOSURE, "exposure", units, tolerance=0.5,
                              show=lambda v: f"{v * EXPOSURE_UNIT_US:g} us")
        self._set(cv2.CAP_PROP_AUTO_WB, "auto_wb", 0.0, tolerance=0.0)
        if self.gain is not None:
            self._set(cv2.CAP_PROP_GAIN, "gain", float(self.gain), tolerance=0.5)
        self._set(cv2.CAP_PROP_BUFFERSIZE, "buffersize", 1.0, tolerance=0.0)
        self.exposure_us = got_units * EXPOSURE_UNIT_US if got_units > 0 else None
        if self.exposure_us is not None:
            self.log.info("%s: exposure %g us requested, %g us applied (the driver's %g x 100 us)", self.device,
                          req.link.exposure_us, self.exposure_us, got_units)
        link = req.link.with_exposure(self.exposure_us) if self.exposure_us else req.link
        self._scene = replace(req, link=link)
        self._index = 0

    def read(self, timeout: float = 2.0) -> Frame:
        cap = self._cap
        if cap is None:
            raise CameraError(f"{self.device}: read() before start()")
        t0 = time.monotonic()
        ok, image = cap.read()
        if not ok or image is None:
            if time.monotonic() - t0 >= timeout:
                raise CameraTimeout(f"{self.device}: no frame within {timeout} s")
            raise CameraError(f"{self.device}: the camera delivered no frame (unplugged or stream ended)")
        ts = self._timestamp_ns()
        # OpenCV delivers B, G, R: handed over as it is (no conversion); the preprocessor reads the configured
        # plane, or another where that one clips (receiver/frontend/planes.py).  "gray" is the green plane.
        if image.ndim == 3 and self._scene.channel not in PLANES:
            image = cv2.extractChannel(image, plane_index("BGR", "green"))
        h, w = image.shape[:2]
        if (w, h) != (self._scene.width, self._scene.height):
            self._scene = replace(self._scene, width=w, height=h)
        frame = Frame(image=image, index=self._index, timestamp_ns=ts, exposure_us=self.exposure_us,
                      source=str(self.device), colours="BGR")
        self._index += 1
        return frame

    def _timestamp_ns(self) -> int:
        """The driver's buffer timestamp (ms on the monotonic clock through OpenCV), else now."""
        now = time.monotonic_ns()
        try:
            assert self._cap is not None
            ms = float(self._cap.get(cv2.CAP_PROP_POS_MSEC))
        except Exception:
            ms = 0.0
        if ms > 0 and abs(ms * 1e6 - now) < 10e9:  # a monotonic-clock stamp (not a file position)
            self._driver_clock = True
            return int(round(ms * 1e6))
        return now

    def stop(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()
