"""Raw Bayer frames: the sensor's packed formats, unpacked to the green sites the receiver decodes.

A raw frame is what the sensor sent over CSI-2, before the ISP: linear light, no sharpening,
no denoise, no tone curve.  picamera2 names the formats as libcamera does:

* ``S<order><bits>`` (e.g. ``SRGGB10``): one pixel per little-endian 16-bit word, the value in
  the low ``bits`` bits (``S<order>8``: one byte per pixel; ``S<order>16``: full 16 bits);
* ``S<order>10_CSI2P``: MIPI CSI-2 RAW10, 4 pixels in 5 bytes: the 8 high bits of pixels
  0..3, then one byte holding their 2 low bits (pixel 0 in bits 0-1, ... pixel 3 in bits 6-7);
* ``S<order>12_CSI2P``: MIPI CSI-2 RAW12, 2 pixels in 3 bytes: the 8 high bits of pixels 0
  and 1, then one byte with their 4 low bits (pixel 0 in bits 0-3, pixel 1 in bits 4-7).

``<order>`` is the colour of the 2x2 tile's pixels in reading order (RGGB, GRBG, GBRG, BGGR).
Each image row is ``stride`` bytes (picamera2's ``config["stride"]``; padding at the right).

The green sites: every row has one green pixel in each pair of columns (at an odd column in
an RGGB/BGGR row 0, at an even one in row 1, and the reverse for GRBG/GBRG).  Taking them row
by row keeps every sensor row, and so the rolling shutter's row timing, and gives a plane of
``width / 2`` columns: plane column ``j`` is sensor column ``2j`` or ``2j + 1``.

The black level: libcamera reports ``SensorBlackLevels`` scaled to 16 bits (e.g. 4096 for a
10-bit sensor's 64); :func:`black_level_from_metadata` brings it to the format's own units.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

ORDERS = ("RGGB", "GRBG", "GBRG", "BGGR")
_FORMAT = re.compile(r"S(RGGB|GRBG|GBRG|BGGR)(8|10|12|16)(_CSI2P)?")
# formats picamera2 knows that this module does not unpack, with what to ask for instead
_KNOWN_UNSUPPORTED = re.compile(r"(RGGB|GRBG|GBRG|BGGR)_PISP_COMP\d|R(8|10|12|16)(_CSI2P)?")


class RawFormatError(ValueError):
    """A raw format the receiver cannot unpack, or a buffer that does not fit its format."""


@dataclass(frozen=True)
class RawFormat:
    name: str  # e.g. "SRGGB10_CSI2P"
    order: str  # "RGGB", ...
    bits: int  # 8, 10, 12 or 16
    packed: bool  # CSI-2 packed (10/12 bits only)

    def row_bytes(self, width: int) -> int:
        """Bytes of pixel data in one row of ``width`` pixels (without padding)."""
        if self.packed:
            return width * self.bits // 8
        return width * (1 if self.bits == 8 else 2)

    def green_first_column(self, row_parity: int) -> int:
        """0 or 1: the column parity of the green sites in rows of this parity."""
        even_rows = 1 if self.order in ("RGGB", "BGGR") else 0
        return even_rows if row_parity == 0 else 1 - even_rows

    @property
    def full_scale(self) -> int:
        return (1 << self.bits) - 1


def parse_format(name: str) -> RawFormat:
    """The :class:`RawFormat` of a libcamera/picamera2 format name; a one-line error otherwise."""
    if not isinstance(name, str):
        raise RawFormatError(f"a raw format must be a name such as 'SRGGB10_CSI2P', got {name!r}")
    m = _FORMAT.fullmatch(name.strip().upper())
    if m is None or (m.group(3) and m.group(2) not in ("10", "12")):
        hint = ""
        if _KNOWN_UNSUPPORTED.fullmatch(name.strip().upper()):
            hint = (" (compressed or monochrome raw is not unpacked here: on a Pi 5 ask for an "
                    "uncompressed format such as SRGGB16)")
        raise RawFormatError(f"unknown raw format {name!r}{hint}; this receiver unpacks "
                             f"S<RGGB|GRBG|GBRG|BGGR><8|10|12|16> and S<order>10_CSI2P / S<order>12_CSI2P")
    order, bits, packed = m.group(1), int(m.group(2)), bool(m.group(3))
    return RawFormat(f"S{order}{bits}{'_CSI2P' if packed else ''}", order, bits, packed)


def _rows(buf: np.ndarray, fmt: RawFormat, width: int) -> np.ndarray:
    """The buffer as (rows, stride) bytes, checked against the format and width."""
    if buf.dtype != np.uint8:
        buf = buf.view(np.uint8) if buf.flags.c_contiguous else np.ascontiguousarray(buf).view(np.uint8)
    if buf.ndim != 2:
        raise RawFormatError(f"a {fmt.name} buffer must be 2-D (rows, stride bytes), got shape {buf.shape}")
    if width % (4 if fmt.packed and fmt.bits == 10 else 2):
        raise RawFormatError(f"{fmt.name}: width {width} is not a whole number of pixel groups")
    need = fmt.row_bytes(width)
    if buf.shape[1] < need:
        raise RawFormatError(f"{fmt.name}: rows of {buf.shape[1]} bytes are too short for {width} pixels "
                             f"({need} bytes)")
    return buf


def unpack(buf: np.ndarray, fmt: RawFormat | str, width: int) -> np.ndarray:
    """Every pixel of a raw buffer as uint16 (rows, width), in the format's own units."""
    fmt = parse_format(fmt) if isinstance(fmt, str) else fmt
    b = _rows(buf, fmt, width)
    h = b.shape[0]
    data = b[:, : fmt.row_bytes(width)]
    if not fmt.packed:
        if fmt.bits == 8:
            return data.astype(np.uint16)
        return np.ascontiguousarray(data).view("<u2").astype(np.uint16, copy=False)
    if fmt.bits == 10:
        g = data.reshape(h, width // 4, 5).astype(np.uint16)
        out = np.empty((h, width // 4, 4), np.uint16)
        for i in range(4):
            out[..., i] = (g[..., i] << 2) | ((g[..., 4] >> (2 * i)) & 3)
        return out.reshape(h, width)
    g = data.reshape(h, width // 2, 3).astype(np.uint16)
    out = np.empty((h, width // 2, 2), np.uint16)
    out[..., 0] = (g[..., 0] << 4) | (g[..., 2] & 15)
    out[..., 1] = (g[..., 1] << 4) | (g[..., 2] >> 4)
    return out.reshape(h, width)


def pack(pixels: np.ndarray, fmt: RawFormat | str, stride: int | None = None) -> np.ndarray:
    """The inverse of :func:`unpack`: uint16 pixels (rows, width) as the format's bytes (rows, stride)."""
    fmt = parse_format(fmt) if isinstance(fmt, str) else fmt
    p = np.asarray(pixels)
    if p.ndim != 2:
        raise RawFormatError(f"pixels to pack must be 2-D, got shape {p.shape}")
    h, w = p.shape
    if w % (4 if fmt.packed and fmt.bits == 10 else 2):
        raise RawFormatError(f"{fmt.name}: width {w} is not a whole number of pixel groups")
    if p.size and int(p.max()) > fmt.full_scale:
        raise RawFormatError(f"{fmt.name}: pixel value {int(p.max())} exceeds {fmt.full_scale}")
    p = p.astype(np.uint16)
    need = fmt.row_bytes(w)
    stride = need if stride is None else int(stride)
    if stride < need:
        raise RawFormatError(f"{fmt.name}: stride {stride} is shorter than a row ({need} bytes)")
    out = np.zeros((h, stride), np.uint8)
    if not fmt.packed:
        data = p.astype(np.uint8) if fmt.bits == 8 else p.astype("<u2").view(np.uint8)
        out[:, :need] = data.reshape(h, need)
        return out
    if fmt.bits == 10:
        q = p.reshape(h, w // 4, 4)
        g = np.empty((h, w // 4, 5), np.uint8)
        g[..., :4] = (q >> 2).astype(np.uint8)
        g[..., 4] = ((q[..., 0] & 3) | ((q[..., 1] & 3) << 2) | ((q[..., 2] & 3) << 4) | ((q[..., 3] & 3) << 6)).astype(np.uint8)
    else:
        q = p.reshape(h, w // 2, 2)
        g = np.empty((h, w // 2, 3), np.uint8)
        g[..., :2] = (q >> 4).astype(np.uint8)
        g[..., 2] = ((q[..., 0] & 15) | ((q[..., 1] & 15) << 4)).astype(np.uint8)
    out[:, :need] = g.reshape(h, need)
    return out


def _green_rows(rows: np.ndarray, fmt: RawFormat, width: int, parity: int) -> np.ndarray:
    """Green sites of rows that all share one green column parity: uint16 (n, width // 2)."""
    n = rows.shape[0]
    if not fmt.packed:
        if fmt.bits == 8:
            return rows[:, parity:width:2].astype(np.uint16)
        words = np.ascontiguousarray(rows[:, : 2 * width]).view("<u2")
        return words[:, parity::2].astype(np.uint16)
    if fmt.bits == 10:  # 4 pixels per 5 bytes: greens are pixels (parity, parity + 2) of each group
        g = rows[:, : width * 5 // 4].reshape(n, width // 4, 5)
        lsb = g[..., 4]
        out = np.empty((n, width // 4, 2), np.uint16)
        for k, i in enumerate((parity, parity + 2)):
            out[..., k] = (g[..., i].astype(np.uint16) << 2) | ((lsb >> (2 * i)) & 3)
        return out.reshape(n, width // 2)
    g = rows[:, : width * 3 // 2].reshape(n, width // 2, 3)  # 2 pixels per 3 bytes: one green each
    hi = g[..., parity].astype(np.uint16) << 4
    lo = (g[..., 2] >> (4 * parity)) & 15
    return hi | lo


def green_plane(buf: np.ndarray, fmt: RawFormat | str, width: int) -> np.ndarray:
    """The green sites of every sensor row: uint16 (rows, width // 2), the format's units.

    Reads the packed bytes directly (no full unpack): about a third of the work of
    :func:`unpack` followed by picking the sites.
    """
    fmt = parse_format(fmt) if isinstance(fmt, str) else fmt
    b = _rows(buf, fmt, width)
    out = np.empty((b.shape[0], width // 2), np.uint16)
    for parity in (0, 1):
        out[parity::2] = _green_rows(b[parity::2], fmt, width, fmt.green_first_column(parity))
    return out


def green_sites(pixels: np.ndarray, fmt: RawFormat | str) -> np.ndarray:
    """The green sites of unpacked pixels (rows, width): the reference :func:`green_plane` must match."""
    fmt = parse_format(fmt) if isinstance(fmt, str) else fmt
    out = np.empty((pixels.shape[0], pixels.shape[1] // 2), pixels.dtype)
    for parity in (0, 1):
        out[parity::2] = pixels[parity::2, fmt.green_first_column(parity)::2]
    return out


def mosaic(planes: dict[str, np.ndarray], fmt: RawFormat | str) -> np.ndarray:
    """A Bayer mosaic (rows, width) from full-size ``{"red", "green", "blue"}`` planes (the simulator's)."""
    fmt = parse_format(fmt) if isinstance(fmt, str) else fmt
    g = planes["green"]
    out = np.empty_like(g)
    colour = {"R": planes["red"], "G": g, "B": planes["blue"]}
    for dy in (0, 1):
        for dx in (0, 1):
            c = fmt.order[2 * dy + dx]
            out[dy::2, dx::2] = colour[c][dy::2, dx::2]
    return out


def black_level_from_metadata(metadata: dict, fmt: RawFormat) -> float:
    """The black level in the format's units from libcamera's ``SensorBlackLevels`` (16-bit scale).

    The mean of the two green channels' levels (libcamera orders them R, Gr, Gb, B); 0 when the
    metadata carries none.
    """
    levels = metadata.get("SensorBlackLevels") if metadata else None
    if not levels:
        return 0.0
    try:
        vals = [float(v) for v in levels]
    except (TypeError, ValueError):
        raise RawFormatError(f"SensorBlackLevels must be numbers, got {levels!r}") from None
    if len(vals) == 4:  # libcamera's order is R, Gr, Gb, B whatever the tile: the greens are 1 and 2
        vals = vals[1:3]
    return sum(vals) / len(vals) / float(1 << (16 - fmt.bits))


def _group(fmt: RawFormat) -> tuple[int, int]:
    """(pixels, bytes) of the smallest run of a row that starts on a whole byte and a Bayer pair."""
    if fmt.packed:
        return (4, 5) if fmt.bits == 10 else (2, 3)
    return (2, 2) if fmt.bits == 8 else (2, 4)


class GreenPlane:
    """The green sites of a raw buffer as a 2-D plane, unpacked only where it is read.

    ``plane[:, a:b]`` unpacks just the bytes of columns ``a..b`` (the decoder's ROI: a few
    hundred bytes a frame); ``np.asarray(plane)`` unpacks everything.  Shape ``(rows, width // 2)``,
    dtype uint16, in the format's units.  ``keep`` is held for as long as the plane is (the
    camera request whose buffer this is).
    """

    ndim = 2
    dtype = np.dtype(np.uint16)

    def __init__(self, buf: np.ndarray, fmt: RawFormat | str, width: int, keep=None) -> None:
        self.fmt = parse_format(fmt) if isinstance(fmt, str) else fmt
        self.buf = _rows(buf, self.fmt, width)
        self.width = int(width)
        self.shape = (self.buf.shape[0], self.width // 2)
        self._keep = keep

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    def columns(self, start: int, stop: int) -> np.ndarray:
        """Green columns ``start..stop`` of every row (0 <= start < stop <= width // 2)."""
        px, nbytes = _group(self.fmt)
        per = px // 2  # green columns per group
        g0, g1 = start // per, -(-stop // per)
        sub = green_plane(self.buf[:, g0 * nbytes : g1 * nbytes], self.fmt, (g1 - g0) * px)
        return sub[:, start - g0 * per : stop - g0 * per]

    def __getitem__(self, key):
        rows, cols = key if isinstance(key, tuple) and len(key) == 2 else (key, slice(None))
        if isinstance(cols, slice):
            start, stop, step = cols.indices(self.shape[1])
            if step > 0 and stop > start and (stop - start) * 2 < self.shape[1]:
                return self.columns(start, stop)[rows, ::step]
        return self.__array__()[rows, cols]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        full = green_plane(self.buf, self.fmt, self.width)
        return full if dtype is None else full.astype(dtype)

    def __len__(self) -> int:
        return self.shape[0]
