"""The ROI's row resampling to the canonical rows per chip and back (receiver.frontend.resample)."""

from __future__ import annotations

import numpy as np
import pytest

from receiver.frontend import resample as rs
from receiver.phy import exposure


def _exposed(n_rows: int, rows_per_chip: float, esr: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A row signal from the project's exposure integral: (values at each row, chips)."""
    rng = np.random.default_rng(seed)
    chips = rng.integers(0, 2, 400).astype(float)
    t = 0.37 + np.arange(n_rows) / rows_per_chip  # exposure starts, in chips
    return exposure.integrate_rows(chips, 0.0, 1.0, t, esr), chips


@pytest.mark.parametrize("npps", [3.26, 5.0, 6.23, 7.07, 9.0])
def test_round_trip_of_an_exposed_signal_is_close(npps):
    # a smooth (ESR 1) rolling-shutter signal: forward to 5 rows per chip, back to the ROI rows
    x, _ = _exposed(1080, npps, 1.0)
    r = rs.RowResampler(1080, npps)
    assert r.length == rs.canonical_length(1080, npps / 5.0)
    assert abs(r.length - (1079 * 5.0 / npps + 1)) < 1.0
    back = r.back(r.forward(x[:, None]))[:, 0]
    err = np.abs(back - x)[3:-3]
    # linear interpolation of a piecewise-linear signal: exact between kinks; the box mean (downsampling)
    # smooths a little more; both far below the chip swing of 1
    assert err.max() < (1e-6 if npps == 5.0 else 0.1), err.max()
    assert err.mean() < (1e-6 if npps == 5.0 else 0.015)


def test_at_the_canonical_rate_resampling_is_the_identity():
    x = np.random.default_rng(1).standard_normal((300, 16)).astype(np.float32)
    r = rs.RowResampler(300, 5.0)
    np.testing.assert_allclose(r.forward(x), x, atol=1e-6)
    np.testing.assert_allclose(r.back(x), x, atol=1e-6)


def test_weights_sum_to_one_and_constants_survive():
    for ratio in (0.4, 1.0, 1.37, 1.8):
        pos = np.arange(rs.canonical_length(500, ratio)) * ratio
        idx, w = rs.taps(500, pos, ratio)
        np.testing.assert_allclose(w.sum(axis=-1), 1.0, atol=1e-9)
        assert idx.min() >= 0 and idx.max() < 500
        const = np.full((500, 3), 2.5, np.float32)
        np.testing.assert_allclose(rs.apply(const, idx, w), 2.5, atol=1e-5)


def test_downsampling_averages_noise_as_a_box_of_ratio_rows():
    # 9 rows per chip to 5: each canonical sample is the mean of 1.8 rows, so white noise's variance
    # falls to about 1 / 1.8 (between 1/2.8 and 1: partial rows at the box edges)
    noise = np.random.default_rng(2).standard_normal((20000, 1)).astype(np.float32)
    out = rs.to_canonical(noise, 9.0)
    v = float(out[5:-5].var())
    assert 0.4 < v < 0.75, v


def test_timing_is_kept_chip_edges_land_where_they_belong():
    # an instantaneous (ESR ~0) signal sampled at 7 rows per chip: on the canonical grid sample j lies at
    # time j/5 chips, so the chip it falls in must be read there
    npps = 7.0
    x, chips = _exposed(700, npps, 1e-3)
    c = rs.to_canonical(x, npps)
    t = 0.37 + np.arange(len(c)) / 5.0
    frac = t - np.floor(t)
    inner = (frac > 0.2) & (frac < 0.8)  # away from chip edges, where interpolation mixes two chips
    np.testing.assert_array_equal(np.round(c[inner]), chips[np.floor(t[inner]).astype(int)])


def test_batched_taps_match_single_signal_resampling():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((3, 400, 16)).astype(np.float32)
    ratios = np.array([0.5, 1.0, 1.7])
    pos = np.arange(200)[None, :] * ratios[:, None]
    idx, w = rs.taps(400, pos, ratios[:, None])
    batched = rs.apply(x, idx, w)
    for b in range(3):
        i1, w1 = rs.taps(400, pos[b], ratios[b])
        np.testing.assert_allclose(batched[b], rs.apply(x[b], i1, w1), atol=1e-5)


def test_masks_follow_the_rows():
    r = rs.RowResampler(400, 7.0)
    valid = np.ones(400, bool)
    valid[100:120] = False
    cm = r.forward_mask(valid)
    t = np.arange(r.length) * r.ratio
    assert not cm[(t > 101) & (t < 119)].any()
    assert cm[(t < 98) | (t > 122)].all()
    back = r.back_mask(cm)
    assert not back[102:118].any() and back[:95].all() and back[125:].all()


@pytest.mark.parametrize("bad", [0.0, -3.0, float("nan"), float("inf")])
def test_bad_rows_per_chip_is_a_clear_error(bad):
    with pytest.raises(rs.ResampleError, match="rows per chip"):
        rs.RowResampler(100, bad)


def test_empty_roi_and_wrong_height_are_clear_errors():
    with pytest.raises(rs.ResampleError, match="empty"):
        rs.RowResampler(0, 5.0)
    r = rs.RowResampler(100, 6.0)
    with pytest.raises(rs.ResampleError, match="expected 100 rows"):
        r.forward(np.zeros((99, 16)))
