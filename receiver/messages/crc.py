"""Cyclic redundancy checks over bit arrays: the per-packet check of the message layer.

``crc_bits(bits, width)`` is a plain MSB-first CRC with an all-ones initial value (so an all-zero
packet does not pass), one standard generator per width.  The message CRC is CRC-32 (zlib).
"""

from __future__ import annotations

import numpy as np

# Generators without the leading x^width term (Koopman/ITU tables).
POLYNOMIALS = {
    1: 0x1,  # parity
    2: 0x3,
    3: 0x3,  # CRC-3-GSM
    4: 0x3,  # CRC-4-ITU
    5: 0x15,  # CRC-5-ITU
    6: 0x03,  # CRC-6-ITU
    7: 0x09,  # CRC-7 (MMC)
    8: 0x07,  # CRC-8 (ATM HEC)
}


def crc_bits(bits: np.ndarray, width: int) -> np.ndarray:
    """The ``width`` CRC bits (MSB first) of ``bits``; an empty array for width 0."""
    if width == 0:
        return np.zeros(0, dtype=np.uint8)
    if width not in POLYNOMIALS:
        raise ValueError(f"no CRC of width {width} (choose 0-8)")
    poly = POLYNOMIALS[width]
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    reg = mask
    for b in np.asarray(bits, dtype=np.uint8).ravel():
        fb = ((reg & top) != 0) ^ bool(b)
        reg = (reg << 1) & mask
        if fb:
            reg ^= poly
    return np.array([(reg >> (width - 1 - i)) & 1 for i in range(width)], dtype=np.uint8)
