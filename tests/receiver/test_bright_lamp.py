"""A steady lamp beside the source (docs/other_camera.md, finding 19): brighter than the LED, its own top and
bottom edges are a few rows of large common row changes, which had outscored a long exposure's weak bands in
the column search (``receiver.frontend.preprocess.find_columns``); nothing was significant, the brightest
band (the lamp) took the ROI, and nothing was decoded.  The fallback now takes the brightest band of those
significant once each band's largest 1.5 % of row changes are clipped."""

from __future__ import annotations

import numpy as np

from receiver.frontend.preprocess import find_columns
from tests.receiver.other_camera_support import decode_other_camera


def _scene(rng, rows=1080, cols=400):
    """Linear plane: a weakly modulated source at columns 40-120, a bright steady lamp with sharp edges at
    200-360 (rows 60-1020 each), noise everywhere."""
    x = 0.01 * rng.standard_normal((rows, cols))
    chips = np.repeat(rng.integers(0, 2, rows // 5 + 1), 5)[:rows].astype(np.float64)
    lit = slice(60, 1020)
    x[lit, 40:120] += 0.4 + 0.02 * chips[lit, None]  # a long exposure: a small swing on a large level
    x[lit, 200:360] += 0.9
    return x


def test_the_search_takes_the_modulated_source_not_the_lamp_beside_it():
    rng = np.random.default_rng(2)
    x = _scene(rng)
    stride = 4
    c0, modulated, z = find_columns(x[:, ::stride], 16, stride, 6.0)
    # with every 4th column nothing is significant on the whole rows (the lamp's edges have the largest mean):
    # the brightest band of those significant once the edges are clipped, the source's
    assert not modulated and 40 <= c0 <= 120 - 16, (c0, z)
    x[:, 200:360] -= 0.9  # without the lamp, the same band
    assert 40 <= find_columns(x[:, ::stride], 16, stride, 6.0)[0] <= 120 - 16


def test_the_other_camera_with_a_lamp_beside_the_source(tmp_path):
    """IMX219 1080p at 661.6 us (ESR 7.0), a lamp 1.5 times the LED's light 40 columns beside it (clipping in
    green), 20 frames of 18-bit packets (774 data bits): every packet, where none had been decoded."""
    s, _, last = decode_other_camera(tmp_path, "imx219-1080p", 660.0, 154, 20, lamp=1.5)
    assert s.bits >= 700
    assert s.missed == 0 and s.errors == 0 and s.false_packets == 0
    assert not last.idle
