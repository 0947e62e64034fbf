"""The equalizer interface: one small contract that every equalizer honours.

preprocessing gives a :class:`RoiSignal` (linear light of the source's columns,
lit rows only, vertical fall-off compensated); an equalizer returns an
:class:`Equalized` signal: for every ROI row, the chip level (about 0 = LED off,
1 = LED on) at the *start* of that row's exposure window, the convention of
the training targets.  Sync and decoding work on that alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from ..link import LinkParams


@dataclass
class RoiSignal:
    pixels: np.ndarray  # float32 (rows, M): linear light, fall-off compensated
    row0: int  # frame row of pixels[0] (stored-frame coordinates, i.e. after crop_y)
    link: LinkParams  # timing to use (declared or calibrated)
    valid: np.ndarray | None = None  # bool (rows,): rows carrying usable light
    column_weights: np.ndarray | None = None  # (M,) noise-based weights for column combining, optional
    lit: tuple[int, int] | None = None  # rows [start, stop) of pixels that the source lights (None: all)

    def __post_init__(self) -> None:
        if self.pixels.ndim != 2:
            raise ValueError(f"RoiSignal.pixels must be 2-D (rows, columns), got shape {self.pixels.shape}")
        if self.valid is None:
            self.valid = np.ones(self.pixels.shape[0], dtype=bool)

    @property
    def rows(self) -> int:
        return int(self.pixels.shape[0])


@dataclass
class Equalized:
    values: np.ndarray  # float32 (rows,): chip level per ROI row, ~0..1
    valid: np.ndarray  # bool (rows,): False where the equalizer could not produce a value
    warnings: list[str] = field(default_factory=list)
    soft: np.ndarray | None = None  # optional per-row reliability in [0, 1]
    # whether sync should also look for the header alone away from the source's edges: needed where
    # the output smears the trailer's two chips into the header (no or weak equalization)
    sync_on_header_alone: bool = True


@runtime_checkable
class Equalizer(Protocol):
    name: str

    def equalize(self, roi: RoiSignal) -> Equalized: ...
