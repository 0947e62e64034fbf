"""The exposure model (paper Eq. 1-3): every row averages the LED over its exposure window."""

from __future__ import annotations

import numpy as np
import pytest

from receiver.phy import exposure

TS, SYM, EXP = 189, 945, 4440  # the paper's link in 100 ns ticks


def test_step_rises_as_a_ramp_lasting_the_exposure():
    """LED off, then on from t = T: row i sees clip((t_i + t_exp - T) / t_exp, 0, 1)."""
    t_step = 50 * TS + 17
    levels = np.r_[np.zeros(1), np.ones(1)]
    rows = np.arange(200) * float(TS)
    y = exposure.integrate_rows(levels, t_step - 1e6, 1e6, rows, EXP)  # chip 0 = off until t_step
    expect = np.clip((rows + EXP - t_step) / EXP, 0.0, 1.0)
    np.testing.assert_allclose(y, expect, atol=1e-12)
    ramp = np.flatnonzero((y > 0) & (y < 1))
    assert abs(ramp.size - EXP / TS) <= 1  # the ramp lasts t_exp / Ts rows (23.5 here)
    np.testing.assert_allclose(np.diff(y[ramp]), TS / EXP, atol=1e-12)  # and rises linearly


@pytest.mark.parametrize("chips_per_period", [2, 4, 8])
def test_tone_with_period_t_exp_is_nulled(chips_per_period):
    """A periodic chip pattern whose period is t_exp integrates to its mean in every row."""
    chip = EXP / chips_per_period
    k = np.arange(200)
    if chips_per_period == 2:
        levels = (k % 2).astype(float)  # square wave (alternating chips)
    else:
        levels = 0.5 + 0.5 * np.sin(2 * np.pi * k / chips_per_period)  # sinusoid-like steps
    rows = 10 * EXP + np.arange(300) * 37.3  # rows fully inside the pattern, at odd phases
    y = exposure.integrate_rows(levels, 0.0, chip, rows, EXP)
    np.testing.assert_allclose(y, levels[:chips_per_period].mean(), atol=1e-9)
    # a tone at another frequency is not nulled: the test can see the difference
    y2 = exposure.integrate_rows(levels, 0.0, chip * 1.3, rows, EXP)
    assert np.ptp(y2) > 0.01


def test_integrate_rows_equals_overlap_matrix_times_levels():
    rng = np.random.default_rng(0)
    levels = rng.random(60)
    rows = np.sort(rng.uniform(-500, 60 * SYM, 150))
    w = exposure.overlap_matrix(rows, EXP, 12.5, SYM, levels.size)
    np.testing.assert_allclose(w @ levels, exposure.integrate_rows(levels, 12.5, SYM, rows, EXP), atol=1e-12)
    assert np.all(w >= 0) and np.all(w.sum(axis=1) <= 1 + 1e-12)
    inside = (rows >= 12.5) & (rows + EXP <= 12.5 + 60 * SYM)
    np.testing.assert_allclose(w[inside].sum(axis=1), 1.0)  # fully covered windows: weights sum to 1


def test_tick_domain_moving_average_equals_integrate_rows():
    """The paper's generator: chips upsampled to 100 ns ticks, moving average over the exposure."""
    rng = np.random.default_rng(1)
    chips = rng.integers(0, 2, 40).astype(float)
    wave = np.repeat(chips, SYM)  # one sample per tick
    offset = 333
    rows = offset + TS * np.arange(150)
    rows = rows[rows + EXP <= wave.size]
    ma = np.convolve(wave, np.ones(EXP) / EXP, mode="valid")  # ma[t] = mean(wave[t : t + EXP])
    np.testing.assert_allclose(exposure.integrate_rows(chips, 0.0, SYM, rows, EXP), ma[rows], atol=1e-12)


def test_batch_shapes():
    rng = np.random.default_rng(2)
    levels = rng.random((3, 4, 30))
    rows = np.arange(50) * 7.0
    y = exposure.integrate_rows(levels, 0.0, 10.0, rows, 25.0)
    assert y.shape == (3, 4, 50)
    np.testing.assert_allclose(y[2, 1], exposure.integrate_rows(levels[2, 1], 0.0, 10.0, rows, 25.0))
    # one set of rows per waveform
    lv = rng.random((5, 30))
    rs = rng.uniform(0, 200, (5, 20))
    y = exposure.integrate_rows(lv, 0.0, 10.0, rs, 25.0)
    assert y.shape == (5, 20)
    for i in range(5):
        np.testing.assert_allclose(y[i], exposure.integrate_rows(lv[i], 0.0, 10.0, rs[i], 25.0))


def test_outside_the_chips_is_dark_and_short_exposure_samples():
    levels = np.ones(10)
    y = exposure.integrate_rows(levels, 100.0, 10.0, np.array([0.0, 95.0, 150.0, 300.0]), 10.0)
    np.testing.assert_allclose(y, [0.0, 0.5, 1.0, 0.0])
    rng = np.random.default_rng(3)
    lv = rng.random(20)
    t = rng.uniform(0, 200, 100)
    np.testing.assert_allclose(exposure.integrate_rows(lv, 0.0, 10.0, t, 1e-7),
                               exposure.sample_levels(lv, 0.0, 10.0, t), atol=1e-5)


def test_exposure_must_be_positive():
    with pytest.raises(ValueError, match="exposure must be positive"):
        exposure.integrate_rows(np.ones(3), 0.0, 1.0, np.zeros(2), 0.0)


def _rows(bits, esr, rows_per_chip=5.0):
    from receiver.phy import manchester

    chips = manchester.encode(np.asarray(bits, np.uint8)).astype(np.float64)
    t = 2 * 2 + np.arange(int((len(chips) - esr - 6) * rows_per_chip)) / rows_per_chip  # rows inside the chips
    return exposure.integrate_rows(chips, 0.0, 1.0, t, esr)


@pytest.mark.parametrize("k", [2, 3, 4])
def test_an_exposure_of_whole_bits_sees_only_bit_differences(k):
    # ESR 2k: two sequences whose bits k apart differ alike give the same rows (a Manchester null) ...
    rng = np.random.default_rng(k)
    n = 40
    b = rng.integers(0, 2, n)
    chain = np.arange(n) % k == 0  # flip one whole chain b[0], b[k], b[2k], ... made constant first
    b[chain] = 1
    flipped = b.copy()
    flipped[chain] = 0
    a, c = _rows(b, 2.0 * k), _rows(flipped, 2.0 * k)
    np.testing.assert_allclose(a, c, atol=1e-12)
    assert exposure.manchester_null(2.0 * k) == k
    # ... and 10 % off the null the same two sequences differ by a visible amount
    a, c = _rows(b, 2.2 * k), _rows(flipped, 2.2 * k)
    assert np.abs(a - c).max() > 0.01
    assert exposure.manchester_null(2.2 * k) is None


def test_null_classification_and_the_way_out():
    assert exposure.manchester_null(1.98) is None  # ESR 2: one chain of neighbours, no null in practice
    assert exposure.manchester_null(4.07) == 2 and exposure.manchester_null(5.93) == 3
    assert exposure.manchester_null(4.6) is None and exposure.manchester_null(float("nan")) is None
    lo, hi = exposure.off_null_exposures(567.0, 94.5)  # ESR 6.0
    assert exposure.manchester_null(lo / 94.5) is None and exposure.manchester_null(hi / 94.5) is None
    assert lo < 567.0 < hi and hi - lo < 0.25 * 567.0
    assert exposure.off_null_exposures(444.0, 94.5) == (444.0, 444.0)
