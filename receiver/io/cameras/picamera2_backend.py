"""Raspberry Pi cameras through libcamera's Python binding, picamera2.

The stream is a 1920x1080 video configuration with everything automatic switched off:
fixed ``ExposureTime`` and ``AnalogueGain`` (``ExposureTimeMode``/``AnalogueGainMode`` =
manual on libcamera 0.5 and newer, ``AeEnable`` = False on older ones), ``AwbEnable`` =
False, and ``FrameDurationLimits`` fixing the frame rate.  Frames come through
``capture_request()`` (with a timeout, through ``wait(job, timeout)``) so that each one carries its own metadata: the ``ExposureTime`` the
sensor really used (it rounds to whole rows) and the ``SensorTimestamp``.  Frames taken
before the requested exposure has taken effect are discarded.

picamera2 is imported only when this backend is chosen (``apt install python3-picamera2``
on Raspberry Pi OS; a virtual environment needs ``--system-site-packages`` to see it).
"""

from __future__ import annotations

import importlib
from dataclasses import replace

import numpy as np

from receiver.types import Frame, SceneInfo
from receiver.io.cameras.base import Camera, CameraError, CameraTimeout, CameraUnavailable

MANUAL = 1  # libcamera's ExposureTimeModeManual / AnalogueGainModeManual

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


class Picamera2Camera(Camera):
    """A CSI camera on the libcamera stack.

    Args:
        scene: the scene the daemon expects (size, fps, link timing, gamma); the exposure the
            sensor reports replaces ``scene.link.exposure_us`` once streaming.
        gain: analogue gain.
        camera_num: which camera (0 = first).
        settle_frames: frames to wait for the exposure to take effect before giving up waiting
            (then frames are accepted with a warning; their reported exposure still travels).
        module: the picamera2 module to use (tests pass a stand-in); default imports it.
    """

    name = "picamera2"
    live = True

    def __init__(self, scene: SceneInfo, gain: float = 1.0, camera_num: int = 0,
                 settle_frames: int = 30, buffer_count: int = 4, module=None) -> None:
        super().__init__()
        self.requested = scene
        self.gain = float(gain)
        self.camera_num = int(camera_num)
        self.settle_frames = int(settle_frames)
        self.buffer_count = int(buffer_count)
        self._module = module
        self._cam = None
        self._scene = scene
        self._index = 0
        self._settled = False
        self.discarded = 0
        self.controls: dict = {}

    @property
    def scene(self) -> SceneInfo:
        return self._scene

    def build_controls(self, available: dict) -> dict:
        """The controls for a fixed exposure, given the camera's ``camera_controls``."""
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
            controls["NoiseReductionMode"] = 0  # no temporal denoise smearing the bands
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

    def start(self) -> None:
        mod = self._module or import_picamera2()
        try:
            cam = mod.Picamera2(self.camera_num)
        except (IndexError, RuntimeError, OSError) as e:
            raise CameraError(f"picamera2: cannot open camera {self.camera_num}: {e}") from e
        self._cam = cam
        try:
            available = dict(getattr(cam, "camera_controls", {}) or {})
            self.controls = self.build_controls(available)
            size = (self.requested.width, self.requested.height)
            config = cam.create_video_configuration(main={"size": size, "format": "RGB888"},
                                                    controls=dict(self.controls),
                                                    buffer_count=self.buffer_count)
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
        cam = self._cam
        if hasattr(cam, "wait"):
            job = cam.capture_request(wait=False)
            return cam.wait(job, timeout=timeout)
        return cam.capture_request()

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
            try:
                md = request.get_metadata()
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
                image = np.array(request.make_array("main"), copy=True)
            finally:
                request.release()
            if image.ndim == 3 and image.shape[2] >= 3:
                image = np.ascontiguousarray(image[..., 2::-1])  # picamera2's RGB888 is B, G, R in memory
            if exp is not None and abs(exp - self._scene.link.exposure_us) > 1e-6:
                self._scene = replace(self._scene, link=self._scene.link.with_exposure(float(exp)))
            frame = Frame(image=image, index=self._index, timestamp_ns=md.get("SensorTimestamp"),
                          exposure_us=None if exp is None else float(exp),
                          source=f"picamera2:{self.camera_num}")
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
