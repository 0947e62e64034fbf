"""``repair_outlier_rows`` must never touch real signal, whatever the rows per chip (issue 16, item 9).

A real Pi 5 capture of short laser pulses (9 us rows, 2-row gaps between pulses) had its gaps
"repaired" by a 5-row median that assumed chips of 5 rows or more.  The signals here are made
by the exposure integral of receiver.phy (short exposures, so the chips stay sharp).
"""

from __future__ import annotations

import numpy as np
import pytest

from receiver.frontend.preprocess import repair_outlier_rows, running_median3
from receiver.phy.exposure import integrate_rows
from receiver.phy.manchester import encode

ROW_US = 9.0
ROWS = 1000
COLS = 16


def _strip(chips: np.ndarray, rows_per_chip: float, exposure_us: float, seed: int = 0) -> np.ndarray:
    """(ROWS, COLS) linear-light pixels of a chip sequence seen through a rolling shutter, mild noise."""
    chip_us = rows_per_chip * ROW_US
    level = integrate_rows(chips.astype(float), 0.0, chip_us, np.arange(ROWS) * ROW_US, exposure_us)
    rng = np.random.default_rng(seed)
    pixels = 0.05 + 0.8 * level[:, None] + rng.normal(0, 0.005, (ROWS, COLS))
    return pixels.astype(np.float32)


def _manchester(n_bits: int, seed: int) -> np.ndarray:
    return encode(np.random.default_rng(seed).integers(0, 2, n_bits))


@pytest.mark.parametrize("rows_per_chip", [2.0, 2.2, 2.5, 3.0, 4.0, 5.0, 6.5])
@pytest.mark.parametrize("exposure_us", [3.0, 9.0])
def test_manchester_signal_is_never_repaired(rows_per_chip, exposure_us):
    chips = _manchester(int(ROWS / rows_per_chip / 2) + 2, seed=int(rows_per_chip * 10))
    pixels = _strip(chips, rows_per_chip, exposure_us)
    before = pixels.copy()
    bad = repair_outlier_rows(pixels, rows_per_chip=rows_per_chip)
    assert bad.tolist() == []
    assert np.array_equal(pixels, before)


@pytest.mark.parametrize("kind", ["gaps", "pulses"])
def test_sparse_two_row_pulses_and_gaps_are_kept(kind):
    """The Pi 5 case: 18 us chips at 9 us rows, i.e. 2-row pulses, or 2-row gaps between long
    pulses, every 100 rows.  The 5-row median (the rule for chips of 3 rows or more, and the only
    rule before) takes all 20 of those rows for hot or dead rows and "repairs" them."""
    level = np.ones(ROWS) if kind == "gaps" else np.zeros(ROWS)
    for start in range(50, ROWS, 100):
        level[start:start + 2] = 1.0 - level[start]
    rng = np.random.default_rng(1)
    pixels = (0.05 + 0.8 * level[:, None] + rng.normal(0, 0.005, (ROWS, COLS))).astype(np.float32)
    before = pixels.copy()
    assert repair_outlier_rows(pixels, rows_per_chip=2.0).tolist() == []
    assert np.array_equal(pixels, before)
    assert repair_outlier_rows(pixels.copy(), rows_per_chip=5.0).size == 20  # what the old rule did


def test_a_hot_row_is_still_repaired_at_two_rows_per_chip():
    chips = _manchester(260, seed=4)
    pixels = _strip(chips, 2.0, 3.0, seed=4)
    dark = int(np.argmin(pixels[100:200].mean(axis=1))) + 100
    pixels[dark] = 1.0  # a hot row in the middle of dark signal
    bad = repair_outlier_rows(pixels, rows_per_chip=2.0)
    assert bad.tolist() == [dark]
    assert pixels[dark].mean() < 0.5


def test_chips_shorter_than_two_rows_are_left_alone():
    """Below 2 rows per chip one row can be a whole chip: nothing is ever repaired."""
    chips = _manchester(600, seed=5)
    pixels = _strip(chips, 1.5, 3.0, seed=5)
    pixels[300] = 1.0
    before = pixels.copy()
    assert repair_outlier_rows(pixels, rows_per_chip=1.5).tolist() == []
    assert np.array_equal(pixels, before)


def test_running_median3_matches_numpy():
    x = np.random.default_rng(1).normal(size=101)
    padded = np.pad(x, 1, mode="edge")
    want = np.median(np.lib.stride_tricks.sliding_window_view(padded, 3), axis=1)
    assert np.array_equal(running_median3(x), want)
