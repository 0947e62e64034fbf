"""Capture directories (docs/spec.md section 2): the reader behind ``occ-rx --replay`` and the writer
behind ``--record`` and ``occ-sim``.

A capture directory holds ``capture.json`` (required), the frames (PNG 8/16-bit gray or colour,
or NPY ``H x W`` / ``H x W x 3`` RGB in uint8, uint16 or float32) and optionally ``truth.json``.

Every malformed input raises :class:`CaptureError` whose message starts with the file it is
about and says what is wrong.  Iterating a :class:`Capture` yields the error object in place of
a bad frame and goes on, so a replay reports a corrupt frame and keeps every good one.

``capture.json`` keys (unknown keys are ignored):

==================  ========  ==========================================================
key                 required  value
==================  ========  ==========================================================
width, height       yes       positive integers: the stored frames' size
row_period_us       yes [1]_  row period ``Ts`` (µs)
exposure_us         yes       exposure the camera reported (µs)
symbol_us           yes       chip time (µs)
format              no        ``"occ-capture/1"``
fps                 no        frame rate, default 30
gamma               no        ``"srgb"`` (default), ``"linear"`` or a positive number ``g``
black_level         no        in the frames' own units, default 0
bit_depth           no        1..16, default 8 (uint8 frames up to 8, uint16 above)
channel             no        ``red``/``green``/``blue``/``gray``, default ``green``
crop_x, crop_y      no        where the stored frames sit in the sensor, default 0
framing             no        packet format, default the paper's
frames              no        list of file names; default ``*.png`` + ``*.npy`` in name order
timestamps_ns       no        one integer per frame; default ``round(i * 1e9 / fps)``
raw_format          no        frames are raw sensor buffers in this packed format (docs/pi.md)
camera_model        no        a camera table entry (``receiver.phy.sensors``, e.g. ``imx708-1080p``)
==================  ========  ==========================================================

.. [1] ``row_period_us`` may be left out when ``camera_model`` names a table entry: the entry's
   row period is used.  When both are given, ``row_period_us`` (what was recorded) wins.

A raw capture (``raw_format``, e.g. ``"SRGGB10_CSI2P"``) stores each frame as an NPY file of the
sensor's packed rows (uint8, ``height`` x stride bytes); ``width``/``height`` are the raw frame's
pixels, ``bit_depth``/``black_level`` its units.  The reader hands out the green sites of every
row (:class:`receiver.io.raw.GreenPlane`, ``width / 2`` columns, unpacked where they are read),
so :attr:`Capture.scene` says ``width / 2`` and ``channel`` ``"gray"``.
"""

from __future__ import annotations

import json
import math
import os
import stat
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from receiver.phy.framing import Framing, FramingError
from receiver.phy.gamma import parse_gamma
from receiver.phy.link import LinkError, LinkParams
from receiver.phy.sensors import SensorError, lookup
from receiver.types import Frame, SceneInfo

FORMAT = "occ-capture/1"
CAPTURE_JSON = "capture.json"
TRUTH_JSON = "truth.json"
CHANNELS = ("red", "green", "blue", "gray")
FRAME_SUFFIXES = (".png", ".npy")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"
REQUIRED_KEYS = ("width", "height", "row_period_us", "exposure_us", "symbol_us")
MAX_JSON_BYTES = 64 << 20  # capture.json: 100,000 frames' names and timestamps are about 4 MB
MAX_SIDE = 16384  # pixels: the largest frame width or height a capture may declare
MAX_FPS = 10_000.0
MIN_FPS = 0.01
MAX_DATA_BITS = 1024  # a packet longer than any sensor's rows can hold is a mistake
FRAME_OVERHEAD = 1 << 16  # bytes a frame file may hold beyond its pixels (PNG chunks, npy header)


class CaptureError(Exception):
    """A capture directory, one of its files or one of its frames is malformed.

    The message always starts with the file concerned; ``path`` holds it too.
    """

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# --------------------------------------------------------------------------- capture.json
def _number(d: dict, key: str, path: Path, default: Any = None, *, positive: bool = False,
            nonneg: bool = False) -> float:
    if key not in d:
        if default is None:
            raise CaptureError(path, f"missing required key {key!r}")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CaptureError(path, f"{key!r} must be a number, got {v!r}")
    if not math.isfinite(v):
        raise CaptureError(path, f"{key!r} must be finite, got {v!r}")
    if positive and v <= 0:
        raise CaptureError(path, f"{key!r} must be positive, got {v!r}")
    if nonneg and v < 0:
        raise CaptureError(path, f"{key!r} must not be negative, got {v!r}")
    return float(v)


def _integer(d: dict, key: str, path: Path, default: int | None = None, *, minimum: int = 0) -> int:
    if key not in d:
        if default is None:
            raise CaptureError(path, f"missing required key {key!r}")
        return default
    v = d[key]
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise CaptureError(path, f"{key!r} must be an integer, got {v!r}")
    if v < minimum:
        raise CaptureError(path, f"{key!r} must be at least {minimum}, got {v!r}")
    return v


def _gamma(d: dict, path: Path) -> str | float:
    try:
        return parse_gamma(d.get("gamma", "srgb"), text_numbers=False)
    except ValueError as e:
        raise CaptureError(path, str(e)) from None


def scene_from_dict(d: dict, path: str | os.PathLike = CAPTURE_JSON) -> SceneInfo:
    """Validate a ``capture.json`` object and build the :class:`SceneInfo` it describes."""
    path = Path(path)
    if not isinstance(d, dict):
        raise CaptureError(path, f"must hold a JSON object, got {type(d).__name__}")
    fmt = d.get("format", FORMAT)
    if not isinstance(fmt, str) or fmt.split("/")[0] != "occ-capture" or fmt.split("/")[-1] != "1":
        raise CaptureError(path, f"unsupported format {fmt!r} (this reader reads {FORMAT!r})")
    camera_model = None
    if d.get("camera_model") is not None:
        if not isinstance(d["camera_model"], str):
            raise CaptureError(path, f"'camera_model' must be a string, got {d['camera_model']!r}")
        try:
            mode = lookup(d["camera_model"])
        except SensorError as e:
            raise CaptureError(path, str(e)) from None
        camera_model = mode.name
        if "row_period_us" not in d:
            d = {**d, "row_period_us": mode.row_period_us}
    for key in REQUIRED_KEYS:
        if key not in d:
            raise CaptureError(path, f"missing required key {key!r}")
    width = _integer(d, "width", path, minimum=1)
    height = _integer(d, "height", path, minimum=1)
    for key, v in (("width", width), ("height", height)):
        if v > MAX_SIDE:
            raise CaptureError(path, f"{key!r} must be at most {MAX_SIDE} pixels, got {v}")
    ts = _number(d, "row_period_us", path, positive=True)
    exp = _number(d, "exposure_us", path, positive=True)
    sym = _number(d, "symbol_us", path, positive=True)
    try:
        link = LinkParams(row_period_us=ts, exposure_us=exp, symbol_us=sym)
    except LinkError as e:
        raise CaptureError(path, f"invalid link parameters: {e}") from None
    fps = _number(d, "fps", path, 30.0, positive=True)
    if not MIN_FPS <= fps <= MAX_FPS:
        raise CaptureError(path, f"'fps' must be from {MIN_FPS:g} to {MAX_FPS:g}, got {fps!r}")
    black = _number(d, "black_level", path, 0.0, nonneg=True)
    bit_depth = _integer(d, "bit_depth", path, 8, minimum=1)
    if bit_depth > 16:
        raise CaptureError(path, f"'bit_depth' must be between 1 and 16, got {bit_depth}")
    channel = d.get("channel", "green")
    if channel not in CHANNELS:
        raise CaptureError(path, f"unknown channel {channel!r} (expected one of {', '.join(CHANNELS)})")
    if black >= 2 ** bit_depth:
        raise CaptureError(path, f"'black_level' {black:g} is not below the full scale 2**bit_depth = {2 ** bit_depth}")
    crop_x = _integer(d, "crop_x", path, 0)
    crop_y = _integer(d, "crop_y", path, 0)
    for key, v in (("crop_x", crop_x), ("crop_y", crop_y)):
        if v > 4 * MAX_SIDE:
            raise CaptureError(path, f"{key!r} must be at most {4 * MAX_SIDE}, got {v}")
    framing = Framing()
    if "framing" in d:
        try:
            framing = Framing.from_dict(d["framing"])
        except (FramingError, TypeError, ValueError) as e:
            raise CaptureError(path, f"invalid 'framing': {e}") from None
        if framing.data_bits > MAX_DATA_BITS or len(framing.header) > 64 or len(framing.trailer) > 64:
            raise CaptureError(path, f"invalid 'framing': at most {MAX_DATA_BITS} data bits and 64 header or "
                                     f"trailer bits, got {framing.data_bits}, {len(framing.header)} and "
                                     f"{len(framing.trailer)}")
    return SceneInfo(link=link, width=width, height=height, fps=fps, gamma=_gamma(d, path),
                     black_level=black, bit_depth=bit_depth, channel=channel, crop_x=crop_x,
                     crop_y=crop_y, framing=framing, camera_model=camera_model)


def scene_to_dict(scene: SceneInfo) -> dict:
    """The ``capture.json`` keys that describe ``scene`` (without ``frames``/``timestamps_ns``)."""
    return {
        "format": FORMAT,
        "width": scene.width,
        "height": scene.height,
        **scene.link.to_dict(),
        "fps": scene.fps,
        "gamma": scene.gamma,
        "black_level": scene.black_level,
        "bit_depth": scene.bit_depth,
        "channel": scene.channel,
        "crop_x": scene.crop_x,
        "crop_y": scene.crop_y,
        "framing": scene.framing.to_dict(),
        **({"camera_model": scene.camera_model} if scene.camera_model else {}),
    }


def regular_file(path: Path, max_bytes: int, inside: Path | None = None) -> int:
    """Check that ``path`` is a regular file (symlinks resolved) of at most ``max_bytes`` bytes and,
    with ``inside``, that it resolves to a place inside that directory; returns its size.

    Checked before the file is opened, so a FIFO never blocks and /dev/zero is never read.
    """
    try:
        real = path.resolve(strict=True)
    except FileNotFoundError:
        raise CaptureError(path, "file not found") from None
    except (OSError, RuntimeError) as e:  # a symlink loop
        raise CaptureError(path, f"cannot resolve the path: {e}") from None
    if inside is not None:
        root = inside.resolve()
        if real != root and root not in real.parents:
            raise CaptureError(path, f"resolves to {real}, outside the capture directory {root}")
    try:
        st = os.stat(real)
    except OSError as e:
        raise CaptureError(path, f"cannot read: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise CaptureError(path, "not a regular file (a FIFO, device or directory is never read)")
    if st.st_size > max_bytes:
        raise CaptureError(path, f"{st.st_size} bytes, more than the {max_bytes} a file of this capture may hold")
    return st.st_size


def _load_json(path: Path, inside: Path | None = None) -> Any:
    regular_file(path, MAX_JSON_BYTES, inside)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CaptureError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CaptureError(path, f"cannot read: {e}") from None
    except MemoryError:
        raise CaptureError(path, "out of memory reading the file") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise CaptureError(path, f"invalid JSON: {e}") from None
    except RecursionError:
        raise CaptureError(path, "invalid JSON: nested too deeply") from None


def read_capture_json(path: str | os.PathLike) -> tuple[SceneInfo, dict]:
    """Read and validate ``capture.json`` (a file, or a directory holding one)."""
    path = Path(path)
    if path.is_dir():
        path = path / CAPTURE_JSON
    if not path.exists() and not path.is_symlink():
        raise CaptureError(path, "missing capture.json (every capture directory needs one, docs/spec.md section 2)")
    raw = _load_json(path, inside=path.parent)
    return scene_from_dict(raw, path), raw


# --------------------------------------------------------------------------- frame files
FRAME_DTYPES = (np.uint8, np.uint16, np.float32)


def _frame_byte_cap(expect: SceneInfo | None) -> int:
    """The most bytes a frame file may hold: its pixels at the widest type (float32 RGB) and some."""
    w, h = (expect.width, expect.height) if expect is not None else (MAX_SIDE, MAX_SIDE)
    return int(w * h * 3 * 4 * 1.1) + FRAME_OVERHEAD


def _check_declared_size(path: Path, w: int, h: int, expect: SceneInfo | None) -> None:
    """A frame's size from its header, before any pixel is decoded (no decompression bomb)."""
    if expect is not None and (w, h) != (expect.width, expect.height):
        raise CaptureError(path, f"wrong size {w}x{h}: capture.json says width={expect.width}, "
                                 f"height={expect.height}")
    if not (1 <= w <= MAX_SIDE and 1 <= h <= MAX_SIDE):
        raise CaptureError(path, f"declares {w}x{h} pixels; at most {MAX_SIDE} per side are read")


def _read_png(path: Path, expect: SceneInfo | None = None) -> np.ndarray:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CaptureError(path, f"cannot read frame: {e}") from None
    if not data.startswith(_PNG_SIGNATURE):
        raise CaptureError(path, "not a PNG file (bad signature)")
    if len(data) < 33 or data[12:16] != b"IHDR":
        raise CaptureError(path, "not a PNG file (no IHDR chunk first)")
    w, h = struct.unpack(">II", data[16:24])
    _check_declared_size(path, w, h, expect)
    if _PNG_IEND not in data[-32:]:
        raise CaptureError(path, "truncated PNG (no IEND chunk at the end)")
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(path, "unreadable PNG (decoder failed: corrupt data)")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        elif img.shape[2] == 1:
            img = img[:, :, 0]
        else:
            raise CaptureError(path, f"PNG with {img.shape[2]} channels is not supported")
    return img


def _npy_header(path: Path, size: int, expect: SceneInfo | None) -> None:
    """Check an NPY file's header (shape, dtype, and that the file holds exactly that many bytes)."""
    fmt = np.lib.format
    try:
        with open(path, "rb") as f:
            version = fmt.read_magic(f)
            if version == (1, 0):
                shape, _, dtype = fmt.read_array_header_1_0(f)
            else:
                shape, _, dtype = fmt.read_array_header_2_0(f)
            offset = f.tell()
    except (ValueError, OSError, EOFError, SyntaxError) as e:
        raise CaptureError(path, f"unreadable or truncated NPY: {e}") from None
    if dtype.hasobject or dtype not in FRAME_DTYPES:
        raise CaptureError(path, f"wrong dtype {dtype}: frames must be uint8, uint16 or float32")
    if not (len(shape) == 2 or (len(shape) == 3 and shape[2] in (1, 3))):
        raise CaptureError(path, f"wrong frame shape {shape}: expected H x W or H x W x 3 (RGB)")
    _check_declared_size(path, int(shape[1]), int(shape[0]), expect)
    need = offset + int(np.prod(shape)) * dtype.itemsize
    if size != need:
        raise CaptureError(path, f"unreadable or truncated NPY: {size} bytes, the header ({shape}, {dtype}) needs {need}")


def _read_npy(path: Path, size: int, expect: SceneInfo | None = None) -> np.ndarray:
    _npy_header(path, size, expect)
    try:
        img = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise CaptureError(path, "frame file not found") from None
    except (ValueError, OSError, EOFError) as e:
        raise CaptureError(path, f"unreadable or truncated NPY: {e}") from None
    if not isinstance(img, np.ndarray):
        raise CaptureError(path, "NPY file does not hold one array")
    return img


def load_frame_file(path: str | os.PathLike[str], expect: SceneInfo | None = None,
                    inside: str | os.PathLike[str] | None = None) -> np.ndarray:
    """Load one frame file: PNG (8/16-bit, gray or colour in RGB order) or NPY, validated.

    ``expect``: the scene the frame must match; its width and height are checked from the file's
    header before any pixel is decoded.  ``inside``: the directory the file must resolve into.
    Only regular files of a plausible size are opened.  Returns ``H x W`` or ``H x W x 3`` (RGB)
    in uint8, uint16 or float32; float frames never hold NaN or inf.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FRAME_SUFFIXES:
        raise CaptureError(path, f"unsupported frame file type {suffix!r} (expected .png or .npy)")
    if not path.exists() and not path.is_symlink():
        raise CaptureError(path, "frame file not found")
    size = regular_file(path, _frame_byte_cap(expect), None if inside is None else Path(inside))
    try:
        img = _read_png(path, expect) if suffix == ".png" else _read_npy(path, size, expect)
    except MemoryError:
        raise CaptureError(path, "out of memory decoding the frame; skipped") from None
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise CaptureError(path, f"wrong frame shape {img.shape}: expected H x W or H x W x 3 (RGB)")
    if img.dtype not in FRAME_DTYPES:
        raise CaptureError(path, f"wrong dtype {img.dtype}: frames must be uint8, uint16 or float32")
    if img.dtype == np.float32 and not np.isfinite(img).all():
        bad = int(np.size(img) - np.count_nonzero(np.isfinite(img)))
        raise CaptureError(path, f"float frame holds {bad} NaN or inf value(s)")
    return img


def check_frame(img: np.ndarray, scene: SceneInfo, path: str | os.PathLike) -> None:
    """Check a frame against the scene: size (width/height) and dtype (bit_depth)."""
    h, w = img.shape[:2]
    if (w, h) != (scene.width, scene.height):
        raise CaptureError(path, f"wrong size {w}x{h}: capture.json says width={scene.width}, "
                                 f"height={scene.height}")
    if img.dtype == np.uint8 and scene.bit_depth > 8:
        raise CaptureError(path, f"wrong dtype uint8 for bit_depth={scene.bit_depth} (expected uint16)")
    if img.dtype == np.uint16 and scene.bit_depth <= 8:
        raise CaptureError(path, f"wrong dtype uint16 for bit_depth={scene.bit_depth} (expected uint8)")
    # Planes are not checked against ``channel``: a single-plane frame is the signal whatever the
    # channel says, and the preprocessor reduces colour frames with channel "gray".


# --------------------------------------------------------------------------- reader
class Capture:
    """A capture directory opened for reading (use :func:`open_capture`)."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        if not self.directory.is_dir():
            raise CaptureError(self.directory, "capture directory not found")
        json_path = self.directory / CAPTURE_JSON
        self.scene, self.raw = read_capture_json(json_path)
        self.raw_format = None
        self.raw_width = 0
        if self.raw.get("raw_format") is not None:
            from dataclasses import replace

            from receiver.io.raw import RawFormatError, parse_format

            try:
                self.raw_format = parse_format(self.raw["raw_format"])
            except RawFormatError as e:
                raise CaptureError(json_path, str(e)) from None
            self.raw_width = self.scene.width
            try:
                self.raw_format.row_bytes(self.raw_width)
                if self.raw_width % 4:
                    raise RawFormatError(f"width {self.raw_width} is not a multiple of 4")
            except RawFormatError as e:
                raise CaptureError(json_path, str(e)) from None
            self.scene = replace(self.scene, width=self.raw_width // 2, channel="gray")
        self.frame_names: list[str] = self._frame_names(json_path)
        self.timestamps_ns: list[int] | None = self._timestamps(json_path)

    def _frame_names(self, json_path: Path) -> list[str]:
        if "frames" not in self.raw:  # every frame-named entry: what is not a regular file is reported per frame
            return sorted(p.name for p in self.directory.iterdir()
                          if p.suffix.lower() in FRAME_SUFFIXES and (p.is_symlink() or not p.is_dir()))
        names = self.raw["frames"]
        if not isinstance(names, list):
            raise CaptureError(json_path, f"'frames' must be a list of file names, got {type(names).__name__}")
        for n in names:
            if not isinstance(n, str) or not n:
                raise CaptureError(json_path, f"'frames' must hold file names, got {n!r}")
            if os.path.isabs(n) or ".." in Path(n).parts:
                raise CaptureError(json_path, f"frame name {n!r} must be relative to the capture directory")
            if Path(n).suffix.lower() not in FRAME_SUFFIXES:
                raise CaptureError(json_path, f"frame {n!r} is neither .png nor .npy")
        return list(names)

    def _timestamps(self, json_path: Path) -> list[int] | None:
        if "timestamps_ns" not in self.raw or self.raw["timestamps_ns"] is None:
            return None
        ts = self.raw["timestamps_ns"]
        if not isinstance(ts, list) or any(isinstance(t, bool) or not isinstance(t, int) or not 0 <= t < 2 ** 63
                                           for t in ts):
            raise CaptureError(json_path, "'timestamps_ns' must be a list of integers from 0 to 2**63 - 1")
        if len(ts) != len(self.frame_names):
            raise CaptureError(json_path, f"wrong number of timestamps: {len(ts)} 'timestamps_ns' for "
                                          f"{len(self.frame_names)} frames")
        return list(ts)

    def __len__(self) -> int:
        return len(self.frame_names)

    def timestamp_ns(self, i: int) -> int:
        if self.timestamps_ns is not None:
            return self.timestamps_ns[i]
        return int(round(i * 1e9 / self.scene.fps))

    def read_frame(self, i: int) -> Frame:
        """Frame ``i``; raises :class:`CaptureError` naming the file for a bad one."""
        name = self.frame_names[i]
        path = self.directory / name
        if not path.exists() and not path.is_symlink():
            raise CaptureError(path, "frame listed in capture.json but missing")
        if self.raw_format is not None:  # packed rows, not a frame of the scene's size
            img = self._green_plane(load_frame_file(path, inside=self.directory), path)
        else:
            img = load_frame_file(path, expect=self.scene, inside=self.directory)
            check_frame(img, self.scene, path)
        return Frame(image=img, index=i, timestamp_ns=self.timestamp_ns(i),
                     exposure_us=self.scene.link.exposure_us, source=str(path))

    def _green_plane(self, buf: np.ndarray, path: Path):
        from receiver.io.raw import GreenPlane, RawFormatError

        fmt = self.raw_format
        assert fmt is not None
        if buf.ndim != 2 or buf.dtype != np.uint8:
            raise CaptureError(path, f"a {fmt.name} frame must be a 2-D uint8 array of packed rows, got "
                                     f"{buf.dtype} {buf.shape}")
        if buf.shape[0] != self.scene.height:
            raise CaptureError(path, f"wrong number of rows {buf.shape[0]}: capture.json says height={self.scene.height}")
        try:
            return GreenPlane(buf, fmt, self.raw_width)
        except RawFormatError as e:
            raise CaptureError(path, str(e)) from None

    def __iter__(self) -> Iterator[Frame | CaptureError]:
        for i in range(len(self)):
            try:
                yield self.read_frame(i)
            except CaptureError as e:
                yield e

    def truth(self) -> dict | None:
        return read_truth(self.directory)


def open_capture(directory: str | os.PathLike) -> Capture:
    """Open a capture directory; raises :class:`CaptureError` if ``capture.json`` is bad."""
    return Capture(directory)


# --------------------------------------------------------------------------- writer
def _remove_quietly(path: Path) -> None:
    try:
        path.unlink()
    except OSError:
        pass


def _write_file(path: Path, data: bytes) -> None:
    """Write a whole file, or none: a partial file (full disk) is removed before the error goes up."""
    try:
        with open(path, "wb") as f:
            f.write(data)
    except OSError:
        _remove_quietly(path)
        raise


def _write_json_atomic(path: Path, obj: Any) -> None:
    """Write, fsync, then rename over ``path``: after a crash or power loss the old or the new
    file is there, whole, never a half-written one."""
    tmp = path.with_name(path.name + ".tmp")
    data = (json.dumps(obj, indent=1) + "\n").encode("utf-8")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    except BaseException:
        _remove_quietly(tmp)
        raise
    os.replace(tmp, path)
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)  # the rename itself
    except OSError:
        pass
    finally:
        os.close(dir_fd)


class CaptureWriter:
    """Write frames and ``capture.json`` into a directory (``--record``, ``occ-sim``).

    ``capture.json`` is rewritten every ``flush_every`` frames and on :meth:`close`, so a
    recording cut short still replays.  Use as a context manager.
    """

    def __init__(self, directory: str | os.PathLike, scene: SceneInfo, fmt: str = "png",
                 extra: dict | None = None, flush_every: int = 30, raw_format: str | None = None):
        if fmt not in ("png", "npy"):
            raise ValueError(f"fmt must be 'png' or 'npy', got {fmt!r}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.scene = scene
        self.fmt = fmt
        self.extra = dict(extra or {})
        self.flush_every = max(1, int(flush_every))
        self.frame_names: list[str] = []
        self.timestamps_ns: list[int | None] = []
        self.closed = False
        self.raw_format = None
        if raw_format is not None:
            from receiver.io.raw import parse_format

            if fmt != "npy":
                raise ValueError("raw frames are stored as NPY (fmt='npy')")
            self.raw_format = parse_format(raw_format)
            self.extra["raw_format"] = self.raw_format.name

    def write(self, frame: Frame | np.ndarray) -> Path:
        if self.closed:
            raise ValueError("CaptureWriter is closed")
        if isinstance(frame, Frame):
            img, ts = frame.image, frame.timestamp_ns
        else:
            img, ts = np.asarray(frame), None
        name = f"frame_{len(self.frame_names):06d}.{self.fmt}"
        path = self.directory / name
        if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise CaptureError(path, f"cannot write a frame of shape {img.shape} (need H x W or H x W x 3)")
        if self.raw_format is not None:
            need = self.raw_format.row_bytes(self.scene.width)
            if img.dtype != np.uint8 or img.ndim != 2 or img.shape[0] != self.scene.height or img.shape[1] < need:
                raise CaptureError(path, f"a {self.raw_format.name} frame must be {self.scene.height} rows of at "
                                         f"least {need} bytes (uint8), got {img.dtype} {img.shape}")
        else:
            check_frame(img, self.scene, path)
        if self.fmt == "png":
            if img.dtype not in (np.uint8, np.uint16):
                raise CaptureError(path, f"PNG frames must be uint8 or uint16, got {img.dtype} (use fmt='npy')")
            out = cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img
            # fast deflate level + RLE: noisy frames barely compress, and this is 2x faster than level 1
            params = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
            ok, png = cv2.imencode(".png", out, params)
            if not ok:
                raise CaptureError(path, "cv2 failed to encode the PNG")
            _write_file(path, png.tobytes())  # an OSError (full disk) says why, unlike cv2.imwrite
        else:
            if img.dtype not in (np.uint8, np.uint16, np.float32):
                raise CaptureError(path, f"NPY frames must be uint8, uint16 or float32, got {img.dtype}")
            try:
                np.save(path, np.ascontiguousarray(img), allow_pickle=False)
            except OSError:
                _remove_quietly(path)
                raise
        self.frame_names.append(name)
        self.timestamps_ns.append(None if ts is None else int(ts))
        if len(self.frame_names) % self.flush_every == 0:
            self.flush()
        return path

    def capture_dict(self) -> dict:
        d = scene_to_dict(self.scene)
        d["frames"] = list(self.frame_names)
        if self.timestamps_ns and all(t is not None for t in self.timestamps_ns):
            d["timestamps_ns"] = list(self.timestamps_ns)
        for k, v in self.extra.items():
            d.setdefault(k, v)
        return d

    def flush(self) -> None:
        _write_json_atomic(self.directory / CAPTURE_JSON, self.capture_dict())

    def close(self) -> None:
        if not self.closed:
            self.flush()
            self.closed = True

    def __enter__(self) -> "CaptureWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- truth.json
def write_truth(directory: str | os.PathLike, truth: dict) -> Path:
    """Write ``truth.json`` (docs/spec.md section 2) into ``directory``."""
    path = Path(directory) / TRUTH_JSON
    _write_json_atomic(path, truth)
    return path


def read_truth(directory: str | os.PathLike) -> dict | None:
    """``truth.json`` of a capture directory, validated; ``None`` if there is none."""
    path = Path(directory)
    if path.is_dir():
        path = path / TRUTH_JSON
    if not path.exists():
        return None
    truth = _load_json(path)
    if not isinstance(truth, dict):
        raise CaptureError(path, "must hold a JSON object")
    packets = truth.get("packets")
    if not isinstance(packets, list):
        raise CaptureError(path, "missing or invalid 'packets' list")
    for i, p in enumerate(packets):
        if not isinstance(p, dict):
            raise CaptureError(path, f"packet {i} is not an object")
        for key in ("frame", "row", "data_bits"):
            if key not in p:
                raise CaptureError(path, f"packet {i} lacks {key!r}")
        if not isinstance(p["data_bits"], str) or set(p["data_bits"]) - {"0", "1"}:
            raise CaptureError(path, f"packet {i}: 'data_bits' must be a string of 0 and 1")
        if isinstance(p["frame"], bool) or not isinstance(p["frame"], int):
            raise CaptureError(path, f"packet {i}: 'frame' must be an integer")
        if isinstance(p["row"], bool) or not isinstance(p["row"], (int, float)) or not math.isfinite(p["row"]):
            raise CaptureError(path, f"packet {i}: 'row' must be a finite number")
    if "framing" in truth:
        try:
            Framing.from_dict(truth["framing"])
        except (FramingError, TypeError) as e:
            raise CaptureError(path, f"invalid 'framing': {e}") from None
    return truth
