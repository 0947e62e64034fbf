"""Small data types that travel between the receiver's stages.

source (camera or replay) -> preprocessing -> equalizer -> sync/decoding -> sinks
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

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


@dataclass
class Frame:
    """One camera frame with the metadata that travels with it."""

    image: np.ndarray  # H x W or H x W x 3 (RGB), uint8/uint16/float32
    index: int
    timestamp_ns: int | None = None
    exposure_us: float | None = None  # what the camera reported for this frame, if anything
    source: str = ""  # file name or camera name, for messages


@dataclass(frozen=True)
class Packet:
    """A decoded packet, published as one JSON line (SPEC section 3)."""

    frame: int
    row: int
    data_bits: str
    data_hex: str
    timestamp_ns: int | None = None
    score: float = 0.0
    row_exact: float | None = None

    def to_dict(self) -> dict:
        d = {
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
        return json.dumps(self.to_dict(), separators=(", ", ": ")) + "\n"


_EVERY_ROW = np.ones(0, dtype=bool)  # RoiSignal's default: replaced by one True per row


@dataclass
class RoiSignal:
    pixels: np.ndarray  # float32 (rows, M): linear light, fall-off compensated
    row0: int  # frame row of pixels[0] (stored-frame coordinates, i.e. after crop_y)
    link: LinkParams  # timing to use (declared or calibrated)
    # bool (rows,): rows carrying usable light; not given (or None): every row
    valid: np.ndarray = field(default_factory=lambda: _EVERY_ROW)
    lit: tuple[int, int] | None = None  # rows [start, stop) of pixels that the source lights (None: all)

    def __post_init__(self) -> None:
        if self.pixels.ndim != 2:
            raise ValueError(f"RoiSignal.pixels must be 2-D (rows, columns), got shape {self.pixels.shape}")
        if self.valid is None or self.valid is _EVERY_ROW:
            self.valid = np.ones(self.pixels.shape[0], dtype=bool)

    @property
    def rows(self) -> int:
        return int(self.pixels.shape[0])
