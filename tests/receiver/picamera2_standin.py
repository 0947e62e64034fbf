"""A STAND-IN for the ``picamera2`` module (there is no Pi camera on a CI machine).

It records every control it is given and behaves like a libcamera sensor in the ways the
backend depends on: the requested exposure is rounded to whole row periods and takes effect
only after a few frames; each request carries ``ExposureTime`` and ``SensorTimestamp``
metadata and must be released.  Tests install it with
``monkeypatch.setitem(sys.modules, "picamera2", picamera2_standin)`` or pass it as ``module``.
"""

from __future__ import annotations

import numpy as np

ROW_PERIOD_US = 18.904
LATENCY_FRAMES = 3  # frames before a new exposure is applied
NEW_CONTROLS = True  # libcamera >= 0.5 lists ExposureTimeMode / AnalogueGainMode

instances: list["Picamera2"] = []


class _Request:
    def __init__(self, cam: "Picamera2", exposure: float, ts: int, image: np.ndarray) -> None:
        self.cam, self.exposure, self.ts, self.image = cam, exposure, ts, image
        self.released = False

    def get_metadata(self) -> dict:
        return {"ExposureTime": self.exposure, "SensorTimestamp": self.ts, "AnalogueGain": 1.0}

    def make_array(self, name: str) -> np.ndarray:
        assert name == "main"
        assert not self.released, "make_array after release"
        return self.image

    def release(self) -> None:
        assert not self.released, "request released twice"
        self.released = True
        self.cam.released += 1


class Picamera2:
    def __init__(self, camera_num: int = 0) -> None:
        self.camera_num = camera_num
        self.controls_log: list[dict] = []
        self.configs: list[dict] = []
        self.started = False
        self.closed = False
        self.frame = 0
        self.requested_exposure = 10000.0  # auto exposure's choice before we set ours
        self.applied_at = None
        self.released = 0
        self.handed_out = 0
        self.stall_after: int | None = None
        self.timeouts: list = []  # frames after which no more frames come (a stall)
        self.camera_controls = {
            "ExposureTime": (30, 3066985, 20000), "AnalogueGain": (1.0, 16.0, 1.0),
            "AeEnable": (False, True, True), "AwbEnable": (False, True, True),
            "FrameDurationLimits": (33333, 3066985, 33333), "NoiseReductionMode": (0, 4, 0),
        }
        if NEW_CONTROLS:
            self.camera_controls["ExposureTimeMode"] = (0, 1, 0)
            self.camera_controls["AnalogueGainMode"] = (0, 1, 0)
        instances.append(self)

    def create_video_configuration(self, main=None, controls=None, buffer_count=4, **kw) -> dict:
        return {"main": dict(main or {}), "controls": dict(controls or {}), "buffer_count": buffer_count}

    def configure(self, config: dict) -> None:
        self.configs.append(config)
        self.size = config["main"]["size"]
        self._apply(config.get("controls", {}))

    def _apply(self, controls: dict) -> None:
        self.controls_log.append(dict(controls))
        if "ExposureTime" in controls:
            self.requested_exposure = round(controls["ExposureTime"] / ROW_PERIOD_US) * ROW_PERIOD_US
            self.applied_at = self.frame + LATENCY_FRAMES

    def set_controls(self, controls: dict) -> None:
        self._apply(controls)

    def start(self) -> None:
        self.started = True

    def capture_request(self, wait=None, flush=None):
        """``wait=False`` gives a job for :meth:`wait`, as picamera2 does; otherwise the request."""
        assert self.started, "capture_request before start"
        if wait is False:
            return ("job", self.frame)
        return self._next_request()

    def wait(self, job, timeout=None) -> _Request:
        assert job[0] == "job"
        self.timeouts.append(timeout)
        if self.stall_after is not None and self.frame >= self.stall_after:
            raise TimeoutError("no request completed")  # concurrent.futures.TimeoutError is this
        return self._next_request()

    def _next_request(self) -> _Request:
        w, h = self.size
        exposure = self.requested_exposure if self.frame >= (self.applied_at or 0) else 10000.0
        img = np.zeros((h, w, 3), np.uint8)
        img[..., 0] = 10  # B (picamera2 RGB888 is B, G, R in memory)
        img[..., 1] = (self.frame * 7) % 256  # G
        img[..., 2] = 200  # R
        req = _Request(self, exposure, 1_000_000_000 + self.frame * 33_333_333, img)
        self.frame += 1
        self.handed_out += 1
        return req

    def stop(self) -> None:
        self.started = False

    def close(self) -> None:
        self.closed = True
