"""The camera table: each common sensor mode's row period and exposure step.

A rolling-shutter sensor starts one row every ``Ts`` (its line length divided by its pixel
rate); the exposure it applies is a whole number of rows (libcamera) or a multiple of a fixed
step (UVC: 100 us).  ``--camera-model`` and a capture's ``camera_model`` key name an entry.

Entries are keyed ``<sensor>-<mode>`` (lower case).  Every entry says where its numbers come
from.  This table is filled in (with sources) by the scene-general equalizer work (issue 12);
the API below is what the rest of the receiver uses.
"""

from __future__ import annotations

import math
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


SENSORS: dict[str, SensorMode] = {
    m.name: m
    for m in (
        SensorMode(
            "imx219-1080p", "IMX219", "Raspberry Pi Camera Module v2", 1920, 1080, 18.904, 18.904,
            "libcamera/kernel imx219 driver: line length 3448 pixels at a 182.4 MHz pixel rate "
            "(the paper's Table 2 and the project's default)",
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
