"""A STAND-IN for the ``picamera2`` module: no Pi camera exists on a CI machine or in a benchmark.

It is not picamera2.  It reproduces, from picamera2's own source (``picamera2/request.py``,
``picamera2/picamera2.py``), what the receiver's backend depends on:

* buffers: each request owns one buffer per configured stream, laid out as libcamera lays
  them out: ``XBGR8888`` = 4 bytes a pixel ``[R, G, B, 255]``, ``RGB888`` = 3 bytes ``[B, G, R]``,
  raw Bayer ``S<order><bits>[_CSI2P]`` = packed rows; every row is ``stride`` bytes (padded to a
  multiple of 64 here, as the Pi's ISP pads);
* copies: ``CompletedRequest.make_array(name)`` returns a fresh copy (``np.copy`` of the
  mapped array), ``make_buffer(name)`` a 1-D copy, ``MappedArray(request, name)`` a view
  sharing the buffer (no copy) valid inside its ``with`` block;
* requests must be released; ``capture_request(wait=False)`` gives a job for ``wait(job, timeout)``;
* a libcamera sensor: the requested ``ExposureTime`` is rounded to whole row periods and takes
  effect only after a few frames; metadata carries ``ExposureTime``, ``SensorTimestamp``,
  ``AnalogueGain`` and ``SensorBlackLevels`` (16-bit scale, order R, Gr, Gb, B);
* ``load_tuning_file`` / ``find_tuning_algo`` and the ``tuning=`` argument (recorded, not applied).

What the ISP writes into a buffer is free here, as it is on a Pi (hardware does it): the
frames are rendered once into a pool of buffers that the requests cycle through.  Set
``feed`` to a function ``feed(camera, stream, k) -> array`` giving frame ``k`` of a stream in
its memory layout (see :func:`rgb_buffer`, :func:`bayer_buffer`), and ``distinct_frames`` to
how many different frames the pool holds.  Tests install the module with
``monkeypatch.setitem(sys.modules, "picamera2", picamera2_standin)`` or pass it as ``module``.
"""

from __future__ import annotations

import copy
from typing import Any
import time

import numpy as np

from receiver.io import raw as rawfmt

ROW_PERIOD_US = 18.904
LATENCY_FRAMES = 3  # frames before a new exposure is applied
NEW_CONTROLS = True  # libcamera >= 0.5 lists ExposureTimeMode / AnalogueGainMode
SENSOR_SIZE = (3280, 2464)  # IMX219
SENSOR_FORMAT = "SRGGB10_CSI2P"
BLACK_LEVEL_16 = 4096  # IMX219: 64 in 10-bit units, reported on the 16-bit scale
RGB_FORMATS = ("XBGR8888", "XRGB8888", "RGB888", "BGR888")

instances: list["Picamera2"] = []
feed: Any = None  # feed(camera, stream_name, k) -> buffer array in the stream's layout; None: a test pattern
distinct_frames = 8  # frames in the buffer pool when ``feed`` is set
pace_fps: float | None = None  # deliver frames in real time at this rate (a sensor's clock); None: at once
max_frames: int | None = None  # after this many frames, every wait times out (the end of a timed run)


def stride_for(fmt: str, width: int) -> int:
    if fmt in ("XBGR8888", "XRGB8888"):
        row = 4 * width
    elif fmt in ("RGB888", "BGR888"):
        row = 3 * width
    else:
        row = rawfmt.parse_format(fmt).row_bytes(width)
    return -(-row // 64) * 64


def rgb_buffer(rgb: np.ndarray, fmt: str) -> np.ndarray:
    """An RGB image (H x W x 3, R G B) as a picamera2 buffer of format ``fmt``: (H, stride) bytes."""
    h, w = rgb.shape[:2]
    out = np.zeros((h, stride_for(fmt, w)), np.uint8)
    if fmt == "XBGR8888":
        px = np.concatenate([rgb, np.full((h, w, 1), 255, np.uint8)], axis=2)  # [R, G, B, 255]
    elif fmt == "XRGB8888":
        px = np.concatenate([rgb[..., ::-1], np.full((h, w, 1), 255, np.uint8)], axis=2)  # [B, G, R, 255]
    elif fmt == "RGB888":
        px = rgb[..., ::-1]  # [B, G, R]
    elif fmt == "BGR888":
        px = rgb  # [R, G, B]
    else:
        raise ValueError(f"stand-in: {fmt} is not an RGB format")
    out[:, : px.shape[1] * px.shape[2]] = px.reshape(h, -1)
    return out


def bayer_buffer(mosaic: np.ndarray, fmt: str) -> np.ndarray:
    """A Bayer mosaic (H x W, sensor units) as the packed rows of ``fmt``."""
    f = rawfmt.parse_format(fmt)
    return rawfmt.pack(mosaic, f, stride=stride_for(fmt, mosaic.shape[1]))


class _Stream(dict):
    pass


class CompletedRequest:
    def __init__(self, cam: "Picamera2", k: int, exposure: float, ts: int, buffers: dict) -> None:
        self.picam2 = cam
        self.k = k
        self.exposure, self.ts = exposure, ts
        self.buffers = buffers  # name -> (H, stride) uint8, shared with the pool
        self.config = copy.deepcopy(cam.camera_config)
        self.stream_map = {name: name for name in buffers}
        self.ref_count = 1
        self.mapped = 0  # MappedArray blocks open
        self.copies = 0  # make_array / make_buffer calls (each one is a full copy)

    def _buffer(self, name: str) -> np.ndarray:
        if self.ref_count <= 0:
            raise RuntimeError("stand-in: buffer used after release()")
        if name not in self.buffers:
            raise RuntimeError(f"Stream {name!r} is not defined")
        if self.picam2.fail_on == "buffer":
            raise RuntimeError("failed to find buffer")
        return self.buffers[name]

    def get_metadata(self) -> dict:
        if self.ref_count <= 0:
            raise RuntimeError("stand-in: get_metadata after release()")
        if self.picam2.fail_on == "metadata":
            raise RuntimeError("stand-in: request has no metadata")
        md: dict[str, Any] = {"ExposureTime": int(round(self.exposure)), "SensorTimestamp": self.ts,
              "AnalogueGain": self.picam2.gain_applied, "DigitalGain": 1.0,
              "FrameDuration": 33333}
        if self.picam2.black_levels is not None:
            md["SensorBlackLevels"] = tuple(self.picam2.black_levels)
        return md

    def make_buffer(self, name: str) -> np.ndarray:
        self.copies += 1
        return np.array(self._buffer(name).reshape(-1), dtype=np.uint8)  # a copy, as picamera2 does

    def make_array(self, name: str) -> np.ndarray:
        with MappedArray(self, name) as m:
            self.copies += 1
            return np.copy(m.array) if m.array.data.c_contiguous else np.ascontiguousarray(m.array)

    def acquire(self) -> None:
        self.ref_count += 1

    def release(self) -> None:
        if self.ref_count <= 0:
            raise RuntimeError("CompletedRequest: lock now has negative ref_count")
        self.ref_count -= 1
        if self.ref_count == 0:
            self.picam2.released += 1


def _shared_array(buf: np.ndarray, config: dict) -> np.ndarray:
    """picamera2's ``Helpers._make_array_shared``: the stream's image view, no copy."""
    fmt, (w, h), stride = config["format"], config["size"], config["stride"]
    a = buf.reshape(h, stride)
    if fmt in ("BGR888", "RGB888"):
        return a[:, : w * 3].reshape(h, w, 3)
    if fmt in ("XBGR8888", "XRGB8888"):
        return a[:, : w * 4].reshape(h, w, 4)
    return a  # raw: (h, stride) bytes


class MappedArray:
    """``with MappedArray(request, "main") as m: m.array`` is the buffer itself (no copy)."""

    def __init__(self, request: CompletedRequest, stream: str, reshape: bool = True, write: bool = True) -> None:
        self.request, self.stream, self.reshape = request, stream, reshape
        self._array: np.ndarray | None = None

    def __enter__(self) -> "MappedArray":
        buf = self.request._buffer(self.stream)
        self._array = _shared_array(buf, self.request.config[self.stream]) if self.reshape else buf.reshape(-1)
        self.request.mapped += 1
        return self

    def __exit__(self, *exc) -> None:
        self._array = None
        self.request.mapped -= 1

    @property
    def array(self):
        return self._array


class Picamera2:
    def __init__(self, camera_num: int = 0, tuning=None) -> None:
        self.camera_num = camera_num
        self.tuning = tuning
        self.controls_log: list[dict] = []
        self.configs: list[dict] = []
        self.camera_config: dict = {}
        self.started = False
        self.closed = False
        self.frame = 0
        self.requested_exposure = 10000.0  # auto exposure's choice before we set ours
        self.applied_at: int | None = None
        self.gain_applied = 1.0
        self.released = 0
        self.handed_out = 0
        self.stall_after: int | None = None
        self.fail_on: str | None = None  # "metadata" or "buffer": that call raises, as a broken request would
        self.black_levels: tuple | None = (BLACK_LEVEL_16,) * 4
        self.timeouts: list = []
        self._pool: list[dict] = []
        self._t0: float | None = None
        self.sensor_dropped = 0  # frames lost for want of a free buffer (paced mode)
        self.lost_frames: list[int] = []  # which ones
        self.sensor_resolution = SENSOR_SIZE
        self.sensor_modes = [
            {"format": SENSOR_FORMAT, "unpacked": SENSOR_FORMAT.split("_")[0], "bit_depth": 10,
             "size": (1920, 1080), "fps": 47.57, "crop_limits": (680, 692, 1920, 1080)},
            {"format": SENSOR_FORMAT, "unpacked": SENSOR_FORMAT.split("_")[0], "bit_depth": 10,
             "size": SENSOR_SIZE, "fps": 21.19, "crop_limits": (0, 0, *SENSOR_SIZE)},
        ]
        self.camera_controls = {
            "ExposureTime": (30, 3066985, 20000), "AnalogueGain": (1.0, 16.0, 1.0),
            "AeEnable": (False, True, True), "AwbEnable": (False, True, True),
            "FrameDurationLimits": (33333, 3066985, 33333), "NoiseReductionMode": (0, 4, 0),
            "Sharpness": (0.0, 16.0, 1.0), "Contrast": (0.0, 32.0, 1.0), "Saturation": (0.0, 32.0, 1.0),
            "Brightness": (-1.0, 1.0, 0.0),
        }
        if NEW_CONTROLS:
            self.camera_controls["ExposureTimeMode"] = (0, 1, 0)
            self.camera_controls["AnalogueGainMode"] = (0, 1, 0)
        instances.append(self)

    # -- tuning files, as picamera2's static methods
    @staticmethod
    def load_tuning_file(tuning_file: str, dir=None) -> dict:
        return {"version": 2.0, "target": "bcm2835", "algorithms": [
            {"rpi.black_level": {"black_level": 4096}},
            {"rpi.contrast": {"ce_enable": 1, "gamma_curve": [0, 0, 1024, 5040, 65535, 65535]}},
            {"rpi.sharpen": {}},
            {"rpi.sdn": {}},
            {"rpi.ccm": {}},
        ]}

    @staticmethod
    def find_tuning_algo(tuning: dict, name: str) -> dict:
        version = tuning.get("version", 1)
        if version == 1:
            return tuning[name]
        return next(algo for algo in tuning["algorithms"] if name in algo)[name]

    @staticmethod
    def global_camera_info() -> list[dict]:
        return [{"Model": "imx219", "Location": 2, "Rotation": 180, "Id": "/base/soc/i2c0mux/i2c@1/imx219@10",
                 "Num": 0}]

    def create_video_configuration(self, main=None, lores=None, raw=None, controls=None, buffer_count=6,
                                   **kw) -> dict:
        main = dict(main or {})
        main.setdefault("format", "XBGR8888")
        main.setdefault("size", (1280, 720))
        config = {"use_case": "video", "main": main, "lores": lores, "buffer_count": buffer_count,
                  "controls": dict(controls or {})}
        if raw is not None:
            raw = dict(raw)
            raw.setdefault("format", SENSOR_FORMAT)
            raw.setdefault("size", main["size"])
        config["raw"] = raw
        return config

    def configure(self, config: dict) -> None:
        streams = {}
        for name in ("main", "raw"):
            s = config.get(name)
            if s is None:
                continue
            fmt = s["format"]
            if name == "main" and fmt not in RGB_FORMATS + ("YUV420",):
                raise RuntimeError(f"Format {fmt} not supported")
            if name == "raw":
                try:
                    rawfmt.parse_format(fmt)
                except rawfmt.RawFormatError as e:
                    raise RuntimeError(f"stand-in: {e}") from None
            w, h = s["size"]
            streams[name] = {"format": fmt, "size": (int(w), int(h)), "stride": stride_for(fmt, int(w))}
        self.configs.append(config)
        self.camera_config = {**streams, "buffer_count": config.get("buffer_count", 6)}
        self.size = streams["main"]["size"]
        self._pool = []
        self._apply(config.get("controls", {}))

    def _apply(self, controls: dict) -> None:
        self.controls_log.append(dict(controls))
        if "ExposureTime" in controls:
            self.requested_exposure = round(controls["ExposureTime"] / ROW_PERIOD_US) * ROW_PERIOD_US
            self.applied_at = self.frame + LATENCY_FRAMES
        if "AnalogueGain" in controls:
            self.gain_applied = float(controls["AnalogueGain"])

    def set_controls(self, controls: dict) -> None:
        self._apply(controls)

    def start(self) -> None:
        """Stream from now on, as libcamera does: the sensor's clock (``pace_fps``) starts here, so a
        reader that begins late finds frames lost.  The fed pool is rendered first (the ISP's work,
        free on a Pi), so rendering it costs the reader nothing."""
        if feed is not None:
            self._buffers(0)
        self.started = True
        self._t0 = time.monotonic() if pace_fps else None

    def capture_request(self, wait=None, flush=None):
        """``wait=False`` gives a job for :meth:`wait`, as picamera2 does; otherwise the request."""
        assert self.started, "capture_request before start"
        if wait is False:
            return ("job", self.frame)
        return self._next_request()

    def wait(self, job, timeout=None) -> CompletedRequest:
        assert job[0] == "job"
        self.timeouts.append(timeout)
        if self.stall_after is not None and self.frame >= self.stall_after:
            raise TimeoutError("no request completed")  # concurrent.futures.TimeoutError is this
        if max_frames is not None and self.frame >= max_frames:
            time.sleep(min(timeout or 0.0, 0.05))
            raise TimeoutError("no request completed (the stand-in's max_frames)")
        if pace_fps:
            # frame k completes at t0 (start()) + k / fps; a reader that falls behind finds it waiting, and libcamera
            # drops what it has no buffer for: frames that were due while the reader lagged are lost
            now = time.monotonic()
            if self._t0 is None:
                self._t0 = now
            due = self._t0 + self.frame / pace_fps
            if due > now:
                time.sleep(due - now)
            else:
                missed = int((now - due) * pace_fps) - (self.camera_config.get("buffer_count", 6) - 1)
                if missed > 0:
                    self.lost_frames.extend(range(self.frame, self.frame + missed))
                    self.frame += missed
                    self.sensor_dropped += missed
        return self._next_request()

    # -- frames
    def _pattern(self, name: str, k: int) -> np.ndarray:
        s = self.camera_config[name]
        w, h = s["size"]
        if name == "raw":
            f = rawfmt.parse_format(s["format"])
            mosaic = np.full((h, w), 64 + (k * 7) % 256, np.uint16)
            return bayer_buffer(np.minimum(mosaic, f.full_scale), s["format"])
        rgb = np.empty((h, w, 3), np.uint8)
        rgb[..., 0], rgb[..., 1], rgb[..., 2] = 200, (k * 7) % 256, 10
        return rgb_buffer(rgb, s["format"])

    def _buffers(self, k: int) -> dict:
        if feed is None:  # the test pattern changes every frame
            return {name: self._pattern(name, k) for name in ("main", "raw") if name in self.camera_config}
        n = max(1, int(distinct_frames))
        while len(self._pool) < n:
            j = len(self._pool)
            self._pool.append({name: self._laid_out(name, feed(self, name, j))
                               for name in ("main", "raw") if name in self.camera_config})
        return self._pool[k % n]

    def _laid_out(self, name: str, rows: np.ndarray) -> np.ndarray:
        """A fed buffer at the stream's stride (rows narrower than the stride are padded, as the ISP pads)."""
        stride = self.camera_config[name]["stride"]
        rows = np.asarray(rows, dtype=np.uint8)
        if rows.ndim != 2 or rows.shape[1] > stride:
            raise ValueError(f"stand-in: a {name} buffer must be (rows, <= {stride} bytes), got {rows.shape}")
        out = np.zeros((rows.shape[0], stride), np.uint8)
        out[:, : rows.shape[1]] = rows
        return out

    def _next_request(self) -> CompletedRequest:
        exposure = self.requested_exposure if self.frame >= (self.applied_at or 0) else 10000.0
        req = CompletedRequest(self, self.frame, exposure, 1_000_000_000 + self.frame * 33_333_333,
                               self._buffers(self.frame))
        self.frame += 1
        self.handed_out += 1
        return req

    def capture_array(self, name: str = "main", wait=None) -> np.ndarray:
        """picamera2's ``capture_array``: the next frame's array, a copy (``make_array``), the request released."""
        req = self.capture_request()
        try:
            return req.make_array(name)
        finally:
            req.release()

    def stop(self) -> None:
        self.started = False

    def close(self) -> None:
        self.closed = True
