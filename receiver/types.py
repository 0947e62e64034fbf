"""Small data types that travel between the receiver's stages.

source (camera or replay) -> preprocessing -> equalizer -> sync/decoding -> sinks
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Protocol

import numpy as np

from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams


@dataclass(frozen=True)
class SceneInfo:
    """What the receiver must know about how a camera produced its frames."""

    link: LinkParams = field(default_factory=LinkParams)
    width: int = 1920
    height: int = 1080
    fps: float = 30.0
    gamma: str | float = "srgb"  # "srgb", a power g (pixel = linear**(1/g)), or 1.0 for linear
    black_level: float = 0.0  # in the frames' own units (DN)
    bit_depth: int = 8  # of integer frames; float frames are taken as 0..1
    channel: str = "green"  # "red", "green", "blue" or "gray"
    crop_x: int = 0
    crop_y: int = 0
    framing: Framing = field(default_factory=Framing)
    camera_model: str | None = None  # camera table entry (receiver.phy.sensors) the frames came from


PLANES = ("red", "green", "blue")


def plane_index(colours: str, name: str) -> int:
    """Where plane ``name`` (red, green, blue) lies on an image's last axis, in the order ``colours`` names
    them (:attr:`Frame.colours`: ``"RGB"``, ``"BGR"``, ``"RGBX"``, ...); ValueError where it names none."""
    return colours.upper().index(name[0].upper())


@dataclass
class Frame:
    """One camera frame with the metadata that travels with it."""

    image: np.ndarray  # H x W, or H x W x 3 or 4 colour planes in the order ``colours`` names; uint8/uint16/float32
    index: int
    timestamp_ns: int | None = None
    exposure_us: float | None = None  # what the camera reported for this frame, if anything
    source: str = ""  # file name or camera name, for messages
    # the planes of a colour ``image`` along its last axis: "RGB" (replay), "BGR" (OpenCV), "RGBX" (a picamera2
    # XBGR8888 buffer; X is unused); ignored for a single plane
    colours: str = "RGB"

    def rgb(self) -> np.ndarray:
        """``image`` as H x W or H x W x 3 in R, G, B order (a view where it already is)."""
        img = self.image
        if img.ndim != 3 or self.colours.upper().startswith("RGB") and img.shape[2] == 3:
            return img
        return img[..., [plane_index(self.colours, p) for p in PLANES]]


def proven_finite(x: np.ndarray) -> bool:
    """True when one sum proves every value of ``x`` finite: a NaN or an inf anywhere makes the sum NaN
    or inf.  False is not proof of the opposite (finite values may overflow the sum): check each then.
    One pass without a temporary, where ``np.isfinite(x).all()`` makes a boolean array first."""
    return math.isfinite(float(np.add.reduce(x, axis=None)))


LINE_CLASSES = ("packet", "message", "stats")  # the ``class`` of each kind of line the receiver writes


def utc_time(t: float | None = None) -> str:
    """Wall-clock time ``t`` (default: now) in ISO 8601 UTC with milliseconds, as gpsd writes it
    (``2026-12-16T14:40:34.123Z``)."""
    t = _time.time() if t is None else float(t)
    return datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"


def json_line(d: dict) -> str:
    """One ``\n``-terminated JSON line, the format of every line the receiver publishes."""
    return json.dumps(d, separators=(", ", ": ")) + "\n"


@dataclass(frozen=True)
class Packet:
    """A decoded packet, published as one JSON line (docs/spec.md section 3).

    ``time`` is the wall clock (ISO 8601 UTC, :func:`utc_time`) at which the receiver published it;
    the daemon sets it, a packet straight from the decoder has none (the line then has no ``time``).
    """

    frame: int
    row: int
    data_bits: str
    data_hex: str
    timestamp_ns: int | None = None
    score: float = 0.0
    row_exact: float | None = None
    time: str | None = None

    line_class = "packet"

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"class": self.line_class}
        if self.time is not None:
            d["time"] = self.time
        d |= {
            "frame": self.frame,
            "row": self.row,
            "data_bits": self.data_bits,
            "data_hex": self.data_hex,
            "timestamp_ns": self.timestamp_ns,
            "score": round(float(self.score), 4),
        }
        if self.row_exact is not None:
            d["row_exact"] = round(float(self.row_exact), 2)
        return d

    def to_json_line(self) -> str:
        return json_line(self.to_dict())


class JsonLine(Protocol):
    """What every sink publishes: a packet, a message, a stats line (SPEC section 3)."""

    def to_dict(self) -> dict: ...

    def to_json_line(self) -> str: ...


def with_time(line: JsonLine, now: str) -> JsonLine:
    """``line`` (a Packet, a Line or any object with ``to_dict()``) with its wall-clock ``time``
    set to ``now``, unless it has one already; placed after ``class`` as gpsd does."""
    if getattr(line, "time", None) is not None:
        return line
    if (dataclasses.is_dataclass(line) and not isinstance(line, type)
            and "time" in {f.name for f in dataclasses.fields(line)}):
        return dataclasses.replace(line, time=now)
    return _Timed(line, now)


class _Timed:
    """A line of another module (e.g. a message) with the receiver's wall-clock time added."""

    def __init__(self, line: JsonLine, time: str) -> None:
        self.line, self.time = line, time

    def to_dict(self) -> dict:
        d = self.line.to_dict()
        if "time" in d:
            return d
        out = {"class": d.pop("class")} if "class" in d else {}
        return out | {"time": self.time} | d

    def to_json_line(self) -> str:
        return json_line(self.to_dict())

    def __getattr__(self, name: str) -> Any:
        return getattr(self.line, name)


@dataclass(frozen=True)
class Line:
    """Any other line of the stream (docs/spec.md section 3): a ``class`` other than "packet" (e.g.
    "stats"), its wall-clock ``time`` and its fields.  A reader of packets skips it."""

    line_class: str
    fields: dict
    time: str | None = None

    def __post_init__(self) -> None:
        if self.line_class == "packet":
            raise ValueError("a packet line is a Packet, not a Line")
        if "class" in self.fields or "time" in self.fields:
            raise ValueError("a Line's fields may not hold the keys 'class' or 'time'")

    def to_dict(self) -> dict:
        d: dict[str, Any] = {"class": self.line_class}
        if self.time is not None:
            d["time"] = self.time
        return d | self.fields

    def to_json_line(self) -> str:
        return json_line(self.to_dict())


_EVERY_ROW = np.ones(0, dtype=bool)  # RoiSignal's default: replaced by one True per row


@dataclass
class RoiSignal:
    pixels: np.ndarray  # float32 (rows, M): linear light, fall-off compensated
    row0: int  # frame row of pixels[0] (stored-frame coordinates, i.e. after crop_y)
    link: LinkParams  # timing to use (declared or calibrated)
    # bool (rows,): rows carrying usable light; not given (or None): every row
    valid: np.ndarray = field(default_factory=lambda: _EVERY_ROW)
    lit: tuple[int, int] | None = None  # rows [start, stop) of pixels that the source lights (None: all)
    # bool (rows,): rows at the sensor's full scale (half their columns saturated), whose light is at least what
    # they read; None: none clips (receiver/frontend/planes.py, clipping)
    clipped: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.pixels.ndim != 2:
            raise ValueError(f"RoiSignal.pixels must be 2-D (rows, columns), got shape {self.pixels.shape}")
        if self.valid is None or self.valid is _EVERY_ROW:
            self.valid = np.ones(self.pixels.shape[0], dtype=bool)

    @property
    def rows(self) -> int:
        return int(self.pixels.shape[0])
