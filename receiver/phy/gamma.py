"""The camera's transfer function (docs/spec.md, capture ``gamma``), written once.

``"srgb"``, a power ``g`` (pixel = linear ** (1/g)) or ``1.0`` for linear data.  The simulator
encodes with it, the receiver's preprocessing decodes with it; :func:`parse_gamma` reads it as
users and files write it (the command lines, the config file, ``capture.json``).
"""

from __future__ import annotations

import math

import numpy as np


def parse_gamma(value: object, text_numbers: bool = True) -> str | float:
    """A gamma as written: ``"srgb"`` or ``"linear"`` (any case), or a positive finite number.

    With ``text_numbers`` a number may also be written as text (``"2.2"``, as on a command line or
    in the config file); ``capture.json`` holds numbers as JSON numbers.  Returns ``"srgb"`` or a
    float (linear is 1.0); raises ``ValueError`` naming the value otherwise.
    """
    msg = f"gamma must be 'srgb', 'linear' or a positive number, got {value!r}"
    if isinstance(value, str):
        word = value.strip().lower()
        if word == "srgb":
            return "srgb"
        if word == "linear":
            return 1.0
        if not text_numbers:
            raise ValueError(msg)
        try:
            g = float(word)
        except ValueError:
            raise ValueError(msg) from None
    elif isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(msg)
    else:
        g = float(value)
    if not (math.isfinite(g) and g > 0):
        raise ValueError(msg)
    return g


def check_gamma(gamma: str | float) -> None:
    """Raise ``ValueError`` unless ``gamma`` is a parsed gamma: ``"srgb"`` or a positive finite number."""
    if isinstance(gamma, str) and gamma != "srgb":
        raise ValueError(f"gamma must be 'srgb' or a positive number, got {gamma!r}")
    parse_gamma(gamma, text_numbers=False)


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
