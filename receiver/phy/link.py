"""Link parameters of a rolling-shutter OCC link (docs/spec.md section 1).

Times are in microseconds.  A row ``i`` of a frame integrates the LED over
``[t_frame + i * Ts, t_frame + i * Ts + t_exp)``; a Manchester chip lasts
``t_sym``.  Everything derived (chips per row, ESR) is computed here once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

DEFAULT_ROW_PERIOD_US = 18.904
DEFAULT_EXPOSURE_US = 444.0
DEFAULT_SYMBOL_US = 94.5
DEFAULT_WIDTH = 1920
DEFAULT_HEIGHT = 1080


class LinkError(ValueError):
    """Raised for link parameters that cannot describe a real link."""


@dataclass(frozen=True)
class LinkParams:
    """Timing of the link as the camera sees it.

    Attributes:
        row_period_us: time between the starts of two consecutive rows (``Ts``).
        exposure_us: exposure time of one row (``t_exp``).
        symbol_us: duration of one Manchester chip (``t_sym``).
    """

    row_period_us: float = DEFAULT_ROW_PERIOD_US
    exposure_us: float = DEFAULT_EXPOSURE_US
    symbol_us: float = DEFAULT_SYMBOL_US

    def __post_init__(self) -> None:
        for name in ("row_period_us", "exposure_us", "symbol_us"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise LinkError(f"{name} must be a number, got {value!r}")
            if not math.isfinite(value) or value <= 0:
                raise LinkError(f"{name} must be a positive finite number of microseconds, got {value!r}")
        if self.row_period_us > 10_000:
            raise LinkError(f"row_period_us={self.row_period_us} is absurd (a row period above 10 ms)")
        if self.exposure_us > 1_000_000:
            raise LinkError(f"exposure_us={self.exposure_us} is absurd (an exposure above 1 s)")
        if self.symbol_us < 0.2 * self.row_period_us:
            raise LinkError(
                f"symbol_us={self.symbol_us} is shorter than a fifth of the row period "
                f"({self.row_period_us} us): the camera cannot resolve such chips"
            )
        if self.symbol_us > 1_000_000:
            raise LinkError(f"symbol_us={self.symbol_us} is absurd (a chip above 1 s)")

    @property
    def rows_per_chip(self) -> float:
        """``Npps = t_sym / Ts``: how many rows one chip spans (about 5 by default)."""
        return self.symbol_us / self.row_period_us

    @property
    def esr(self) -> float:
        """Exposure-to-symbol ratio ``t_exp / t_sym``."""
        return self.exposure_us / self.symbol_us

    @property
    def exposure_rows(self) -> float:
        """The exposure expressed in row periods."""
        return self.exposure_us / self.row_period_us

    def with_exposure(self, exposure_us: float) -> "LinkParams":
        return replace(self, exposure_us=float(exposure_us))

    def to_dict(self) -> dict:
        return {
            "row_period_us": self.row_period_us,
            "exposure_us": self.exposure_us,
            "symbol_us": self.symbol_us,
        }
