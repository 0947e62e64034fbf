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

from receiver.types import RoiSignal


@dataclass
class Equalized:
    values: np.ndarray  # float32 (rows,): chip level per ROI row, ~0..1
    valid: np.ndarray  # bool (rows,): False where the equalizer could not produce a value
    warnings: list[str] = field(default_factory=list)
    # whether sync should also look for the header alone away from the source's edges: needed where
    # the output smears the trailer's two chips into the header (no or weak equalization)
    sync_on_header_alone: bool = True
    # how far, in bits, a correctly decoded packet's start may lie off the ROI's packet train (the
    # decoder's train check, docs/decoding.md step 5): half a bit where the output's chip edges are sharp
    # (the CAEs and mlse: pairs of correct packets within 0.1 bit of each other's train)
    train_tolerance_bits: float = 0.5


def finite_levels(values: np.ndarray, warnings: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """A model's chip levels with every NaN or inf replaced by 0.5, and where they were (those rows are
    not to be decoded); a warning says how many.  No non-finite value ever reaches a decision."""
    bad = ~np.isfinite(values)
    if bad.any():
        warnings.append(f"the model returned {int(bad.sum())} non-finite values; those rows are ignored")
        values = np.where(bad, 0.5, values)
    return values, bad


@runtime_checkable
class Equalizer(Protocol):
    name: str

    def equalize(self, roi: RoiSignal) -> Equalized: ...
