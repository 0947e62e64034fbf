"""NRZ Manchester line code, IEEE 802.3 convention (docs/spec.md section 1).

Data bit 0 is sent as chips (1, 0) and bit 1 as chips (0, 1); chip 1 is LED on.
"""

from __future__ import annotations

import numpy as np


def encode(bits: np.ndarray) -> np.ndarray:
    """Line bits (0/1) to chips (0/1), two chips per bit."""
    b = np.asarray(bits, dtype=np.uint8).ravel()
    if b.size and b.max() > 1:
        raise ValueError("Manchester input must hold only 0 and 1")
    chips = np.empty(2 * b.size, dtype=np.uint8)
    chips[0::2] = 1 - b
    chips[1::2] = b
    return chips


def soft_bits(chip_values: np.ndarray) -> np.ndarray:
    """Soft bit values from chip values (any scale): positive means bit 1.

    For each pair (first, second) the soft value is ``second - first``; its
    magnitude is the decision's margin in the units of the input.
    """
    c = np.asarray(chip_values, dtype=np.float64).ravel()
    if c.size % 2:
        raise ValueError(f"need an even number of chips, got {c.size}")
    return c[1::2] - c[0::2]


def hard_bits(chip_values: np.ndarray) -> np.ndarray:
    """Hard bit decisions (0/1) from chip values."""
    return (soft_bits(chip_values) > 0).astype(np.uint8)
