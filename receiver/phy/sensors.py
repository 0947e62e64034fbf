"""The camera table: each common sensor mode's row period and exposure step.

A rolling-shutter sensor starts one row every ``Ts`` (its line length divided by its pixel
rate); the exposure it applies is a whole number of rows (libcamera) or a multiple of a fixed
step (UVC: 100 us).  ``--camera-model`` and a capture's ``camera_model`` key name an entry.

Entries are keyed ``<sensor>-<mode>`` (lower case).  Every entry says where its numbers come
from: the Raspberry Pi kernel drivers' register values (line length in pixel clocks and the
pixel rate they report, ``Ts = line_length / pixel_rate``, the figure libcamera itself uses for
``lineLength``), or "estimated" where no driver fixes them.  libcamera sets the exposure in
whole lines (IMX708's binned modes in steps of two), so ``exposure_step_us`` is ``Ts`` times
the driver's exposure step.  docs/cameras.md lists the table.
"""

from __future__ import annotations

import math
from typing import Any
from dataclasses import dataclass


class SensorError(ValueError):
    """An unknown camera model name, or an entry that cannot describe a sensor."""


@dataclass(frozen=True)
class SensorMode:
    name: str  # table key, e.g. "imx219-1080p"
    sensor: str  # e.g. "IMX219"
    camera: str  # the product, e.g. "Raspberry Pi Camera Module v2"
    width: int
    height: int
    row_period_us: float  # Ts
    exposure_step_us: float  # granularity of the exposure the sensor applies (Ts for libcamera sensors)
    source: str  # where row_period_us comes from (driver register values, datasheet, measurement)

    def quantize_exposure(self, exposure_us: float) -> float:
        """The exposure the sensor actually applies for a requested one (nearest step, at least one)."""
        steps = max(1, round(exposure_us / self.exposure_step_us))
        return steps * self.exposure_step_us

    def __post_init__(self) -> None:
        for key in ("row_period_us", "exposure_step_us"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SensorError(f"camera table entry {self.name!r}: {key} must be a positive number, got {v!r}")


def _mode(name: str, sensor: str, camera: str, width: int, height: int, *, line_length: int,
          pixel_rate_hz: float, driver: str, exposure_lines: int = 1, scale: float = 1.0,
          note: str = "") -> SensorMode:
    """An entry computed from the driver's register values: ``Ts = line_length / pixel_rate``.

    ``scale`` is sensor rows per output row where the ISP rescales the sensor mode (e.g. Camera
    Module 3's 2304x1296 mode delivered as 1920x1080: 1296/1080 = 1.2 sensor rows per output row,
    so an output row starts every 1.2 Ts).  ``exposure_lines`` is the driver's exposure step.
    """
    ts = line_length / pixel_rate_hz * 1e6
    src = (f"{driver}: line length {line_length} pixels / pixel rate {pixel_rate_hz / 1e6:g} MHz = "
           f"{ts:.4f} us per sensor row")
    if scale != 1.0:
        src += f"; x {scale:g} sensor rows per output row (ISP rescale) = {ts * scale:.4f} us"
    if exposure_lines != 1:
        src += f"; exposure in steps of {exposure_lines} lines"
    if note:
        src += f"; {note}"
    return SensorMode(name, sensor, camera, width, height, ts * scale, ts * exposure_lines, src)


_RPI = "raspberrypi/linux drivers/media/i2c/"
_IMX219: dict[str, Any] = dict(sensor="IMX219", camera="Raspberry Pi Camera Module v2", pixel_rate_hz=182.4e6)
_IMX477: dict[str, Any] = dict(sensor="IMX477", camera="Raspberry Pi HQ Camera", pixel_rate_hz=840e6,
               driver=_RPI + "imx477.c (IMX477_PIXEL_RATE 840 MHz, fixed for all modes; mode line_length_pix)")
_IMX708: dict[str, Any] = dict(sensor="IMX708", camera="Raspberry Pi Camera Module 3 (standard, wide and NoIR: same driver "
               "modes and timings)")

SENSORS: dict[str, SensorMode] = {
    m.name: m
    for m in (
        _mode("imx219-1080p", width=1920, height=1080, line_length=3448, **_IMX219,
              driver=_RPI + "imx219.c (IMX219_PPL_MIN/IMX219_LLP_MIN 3448 = 0x0d78, IMX219_PIXEL_RATE "
              "182.4 MHz, 2 lanes)", note="the paper's Table 2 and the project's default (18.904 us)"),
        _mode("imx219-3280x2464", width=3280, height=2464, line_length=3448, **_IMX219,
              driver=_RPI + "imx219.c (full-resolution mode, LLP 3448, 182.4 MHz, 2 lanes)"),
        _mode("imx219-1640x1232", width=1640, height=1232, line_length=3560,
              sensor="IMX219", camera="Raspberry Pi Camera Module v2", pixel_rate_hz=2 * 182.4e6,
              driver=_RPI + "imx219.c since 'imx219: Scale the pixel rate for analog binning' and "
              "'Increase minimum LLP for binned modes' (rpi-6.6 and later, mainline 6.15: "
              "IMX219_BINNED_LLP_MIN 3560 = 0x0de8; analogue 2x2 binning reads two lines at once, the "
              "driver reports 2 x 182.4 MHz)",
              note="older kernels (digital binning, 30 fps) ran this mode at 3448 / 182.4 MHz = 18.9035 "
              "us: pass --row-period-us 18.904 there"),
        _mode("imx477-2028x1080", width=2028, height=1080, line_length=0x31C4, **_IMX477,
              note="also what picamera2 uses for 1920x1080 output (cropped horizontally, rows unscaled)"),
        _mode("imx477-2028x1520", width=2028, height=1520, line_length=0x31C4, **_IMX477),
        _mode("imx477-4056x3040", width=4056, height=3040, line_length=0x5DC0, **_IMX477),
        _mode("imx477-1332x990", width=1332, height=990, line_length=6664, **_IMX477,
              note="10-bit 120 fps 2x2 binned and cropped mode"),
        _mode("imx708-2304x1296", width=2304, height=1296, line_length=0x1E90, pixel_rate_hz=585.6e6,
              exposure_lines=2, **_IMX708,
              driver=_RPI + "imx708.c (2x2 binned mode: line_length_pix 0x1e90, pixel_rate 585.6 MHz, "
              "exposure_lines_step 2)"),
        _mode("imx708-1080p", width=1920, height=1080, line_length=0x1E90, pixel_rate_hz=585.6e6,
              exposure_lines=2, scale=1296 / 1080, **_IMX708,
              driver=_RPI + "imx708.c (picamera2/libcamera deliver 1920x1080 from the 2x2 binned "
              "2304x1296 mode: line_length_pix 0x1e90, pixel_rate 585.6 MHz, exposure_lines_step 2)"),
        _mode("imx708-4608x2592", width=4608, height=2592, line_length=0x3D20, pixel_rate_hz=595.2e6,
              **_IMX708, driver=_RPI + "imx708.c (full resolution: line_length_pix 0x3d20, pixel_rate "
              "595.2 MHz)"),
        _mode("ov5647-1080p", "OV5647", "Raspberry Pi Camera Module v1", 1920, 1080, line_length=2416,
              pixel_rate_hz=81_666_700,
              driver=_RPI + "ov5647.c (1080p30 10-bit mode: hts 2416, pixel_rate 81666700)",
              note="a 2025 patch ('ov5647: correct the pixel rate', PLL 0x3036 0x62 -> 0x69) makes it "
              "87.5 MHz = 27.611 us: pass --row-period-us 27.611 on such a kernel"),
        SensorMode(
            "uvc-1080p30", "UVC", "a typical USB (UVC) webcam at 1920x1080, 30 fps", 1920, 1080,
            2200 / 74.25, 100.0,
            "estimated from the SMPTE 1080p30 timing most 1080p webcam sensors run (2200 x 1125 "
            "pixel clocks at 74.25 MHz: 2200 / 74.25 MHz = 29.630 us per row, 1125 rows = 33.3 ms); "
            "UVC exposure_time_absolute is in 100 us units (UVC 1.5, section 4.2.2.1.4). Webcams "
            "differ: measure yours (occ-rx --calibrate-every) or give --row-period-us",
        ),
    )
}


def lookup(name: str) -> SensorMode:
    """The table entry called ``name`` (case-insensitive); a clear error listing the names otherwise."""
    key = name.strip().lower()
    try:
        return SENSORS[key]
    except KeyError:
        raise SensorError(f"unknown camera model {name!r}; known: {', '.join(sorted(SENSORS))}") from None
