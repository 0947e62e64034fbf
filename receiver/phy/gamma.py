"""The camera's transfer function (SPEC section 2, ``gamma``), written once.

``"srgb"``, a power ``g`` (pixel = linear ** (1/g)) or ``1.0`` for linear data.  The simulator
encodes with it, the receiver's preprocessing decodes with it.
"""

from __future__ import annotations

import math

import numpy as np


def check_gamma(gamma: str | float) -> None:
    """Raise ``ValueError`` unless ``gamma`` is ``"srgb"`` or a positive finite number."""
    if gamma == "srgb":
        return
    if isinstance(gamma, str) or isinstance(gamma, bool):
        raise ValueError(f"gamma must be 'srgb' or a positive number, got {gamma!r}")
    if not (math.isfinite(float(gamma)) and float(gamma) > 0):
        raise ValueError(f"gamma must be 'srgb' or a positive number, got {gamma!r}")


def encode_gamma(linear: np.ndarray, gamma: str | float) -> np.ndarray:
    """Camera transfer function: linear light (0..1) to pixel value (0..1), clipped."""
    check_gamma(gamma)
    x = np.clip(linear, 0.0, 1.0)
    if gamma == "srgb":
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    g = float(gamma)
    return x if g == 1.0 else np.power(x, 1.0 / g)


def decode_gamma(pixel: np.ndarray, gamma: str | float) -> np.ndarray:
    """Inverse of :func:`encode_gamma`: pixel value (0..1) to linear light."""
    check_gamma(gamma)
    v = np.clip(np.asarray(pixel, dtype=np.float64), 0.0, 1.0)
    if gamma == "srgb":
        return np.where(v <= 0.04045, v / 12.92, np.power((v + 0.055) / 1.055, 2.4))
    g = float(gamma)
    return v if g == 1.0 else np.power(v, g)
