"""The SNR measured from the frames (receiver/frontend/snr.py) against occ-sim's SPEC-defined SNR."""

from __future__ import annotations

import numpy as np
import pytest

from receiver.frontend.binning import BinningConfig
from receiver.frontend.preprocess import PreprocessConfig, Preprocessor
from receiver.frontend.snr import estimate_snr_db, noise_estimate
from receiver.phy.link import LinkParams
from receiver.tools.simulate import SimConfig, simulate_frames
from receiver.types import RoiSignal

NO_BINNING = PreprocessConfig(binning=BinningConfig(enabled=False))  # the ROI's own 16 columns


@pytest.mark.parametrize("exposure_us, row_period_us", [(161.0, 18.904), (633.0, 13.361)])
@pytest.mark.parametrize("snr_db", [5.0, 15.0, 25.0])
def test_estimate_tracks_the_simulated_snr(exposure_us, row_period_us, snr_db):
    """The ROI's own 16 columns (the column binning, which lifts a noisy ROI's SNR by design, is off:
    tests/receiver/test_binning.py)."""
    cfg = SimConfig(link=LinkParams(row_period_us, exposure_us), snr_db=snr_db, source_rows=(0.05, 0.95),
                    seed=8).keep_columns(32)
    pre = Preprocessor(cfg.scene(), NO_BINNING)
    est = [estimate_snr_db(pre.process(f, cfg.scene().link).roi) for f, _ in simulate_frames(cfg, 6)]
    # measured on this generator: 0.6-1.0 dB low (the background is subtracted before the estimate)
    assert all(snr_db - 1.5 <= e <= snr_db + 0.3 for e in est), est


def test_estimate_refuses_what_it_cannot_tell():
    link = LinkParams()
    assert estimate_snr_db(RoiSignal(np.zeros((200, 16), np.float32), 0, link)) is None  # no signal, no noise
    assert estimate_snr_db(RoiSignal(np.ones((200, 1), np.float32), 0, link)) is None  # one column
    assert estimate_snr_db(RoiSignal(np.ones((10, 16), np.float32), 0, link)) is None  # too few rows
    px = np.random.default_rng(0).normal(1.0, 0.1, (300, 16)).astype(np.float32)
    px[5] = np.nan
    s = estimate_snr_db(RoiSignal(px, 0, link, lit=(0, 300)))
    assert s is not None and 19 < s < 21  # 1 / 0.01: 20 dB, the NaN row left out



def _plain_estimate(px: np.ndarray, valid: np.ndarray, lit) -> tuple[float, float] | None:
    """(per-pixel, effective) SNR written the plain way: explicit column differences at every lag."""
    px = px.astype(np.float64)
    rows = valid.copy()
    if lit is not None:
        inside = np.zeros(len(px), bool)
        inside[max(0, lit[0]) : max(0, lit[1])] = True
        rows &= inside
    rows &= np.all(np.isfinite(px), axis=1)
    x = px[rows]
    n, m = x.shape
    if n < 16:
        return None
    xc = x - x.mean(axis=0)

    def half_msd(k):  # sigma^2 (1 - rho(k)): half the mean square of columns k apart
        return float(np.mean(np.square(xc[:, k:] - xc[:, :-k]))) / 2.0

    if m > 4:
        far = list(range(4, min(8, m)))
        sigma2 = sum((m - k) * half_msd(k) for k in far) / sum(m - k for k in far)
        near = [1, 2, 3]
    else:
        sigma2, near = half_msd(1), []
    power = float(np.mean(x * x)) - sigma2
    if not (sigma2 > 0 and power > 0):
        return None
    factor = max(1.0, 1.0 + 2.0 / m * sum((m - k) * (1.0 - half_msd(k) / sigma2) for k in near))
    per_pixel = 10.0 * np.log10(power / sigma2)
    return per_pixel, per_pixel - 10.0 * np.log10(factor)


def test_estimate_equals_the_plain_formula():
    """The Gram-matrix sums give the plain differences' values (to float64 rounding) on ROIs with
    invalid rows, NaN and inf pixels, a lit range or none, 2 to 19 columns."""
    rng = np.random.default_rng(3)
    link = LinkParams()
    compared = 0
    for trial in range(200):
        rows, cols = int(rng.integers(10, 400)), int(rng.integers(2, 20))
        px = rng.normal(1.0, rng.uniform(0.01, 1.0), (rows, cols)).astype(np.float32)
        px += rng.normal(0, 0.05, cols).astype(np.float32)  # a fixed gain step between columns
        valid = rng.random(rows) > 0.1
        if trial % 3 == 0:
            px[rng.integers(0, rows)] = np.nan
        if trial % 5 == 0:
            px[rng.integers(0, rows), 0] = np.inf
        lit = None if trial % 2 else (int(rng.integers(0, 20)), int(rng.integers(50, 500)))
        want = _plain_estimate(px, valid, lit)
        got = noise_estimate(RoiSignal(px, 0, link, lit=lit, valid=valid))
        assert (want is None) == (got is None), trial
        if want is not None:
            compared += 1
            assert abs(got.per_pixel_db - want[0]) < 1e-9 and abs(got.effective_db - want[1]) < 1e-9, (trial, got, want)
            assert estimate_snr_db(RoiSignal(px, 0, link, lit=lit, valid=valid)) == got.effective_db
    assert compared > 150


def _roi_with_noise(kernel, rng, rows=1000, cols=16, sigma=0.1):
    """Chips on every column plus white noise filtered along the row by ``kernel`` (a demosaic-like
    blur or a sharpening): the true per-pixel SNR and the SNR of independent pixels whose column
    mean is as noisy (from the kernel, not estimated)."""
    k = np.asarray(kernel, float)
    s = np.repeat(rng.random(rows // 5 + 1) > 0.5, 5)[:rows] * 0.8 + 0.1
    white = rng.standard_normal((rows, cols + len(k) - 1)) * sigma
    noise = np.stack([np.convolve(r, k, mode="valid") for r in white])
    per_pixel_var = sigma**2 * np.sum(k**2)
    mean_var = sigma**2 * np.sum(np.convolve(np.ones(cols), k) ** 2) / cols**2
    p = float(np.mean(s**2))
    truth = 10 * np.log10(p / per_pixel_var), 10 * np.log10(p / (cols * mean_var))
    return RoiSignal((s[:, None] + noise).astype(np.float32), 0, LinkParams()), truth


@pytest.mark.parametrize("kernel, name", [([1.0], "independent"), ([1, 2, 1], "demosaic-like"),
                                          ([1, 2, 3, 2, 1], "a wider ISP denoise")])
def test_correlated_noise_is_read_as_the_equalizers_see_it(kernel, name):
    """Neighbouring columns that share noise do not make the scene look better than it is: the
    effective SNR is the one whose independent-pixel scene has the same column-mean noise.  (The
    neighbour-difference estimate this replaced read these demosaic-like ROIs 4.7-4.8 dB above their
    per-pixel SNR and 8.8 dB above the effective one, the wider ones 8.0 and 13.9-14.0 dB.)"""
    kernel = np.asarray(kernel, float) / np.sum(kernel)
    rng = np.random.default_rng(11)
    for _ in range(3):
        roi, (per_pixel, effective) = _roi_with_noise(kernel, rng)
        est = noise_estimate(roi)
        assert abs(est.per_pixel_db - per_pixel) < 0.3, (name, est, per_pixel)
        assert abs(est.effective_db - effective) < 0.4, (name, est, effective)
        if len(kernel) > 1:
            assert est.correlation[0] > 0.5  # neighbours share most of their noise


def test_sharpened_noise_is_never_read_better_than_per_pixel():
    """A sharpening filter anti-correlates neighbours, which would make the column mean quieter than
    for independent pixels; the estimate does not count on it."""
    rng = np.random.default_rng(12)
    roi, (per_pixel, effective) = _roi_with_noise([-0.2, 1.4, -0.2], rng)
    est = noise_estimate(roi)
    assert est.correlation[0] < -0.2 and effective > per_pixel + 2.0
    assert abs(est.per_pixel_db - per_pixel) < 0.3 and est.effective_db == est.per_pixel_db


def test_auto_reads_a_demosaiced_scene_by_the_noise_its_equalizers_see():
    """The same occ-sim frames (444 us, 15 dB, independent pixel noise), and a copy with every row
    blurred [1, 2, 1] / 4 across the columns as a demosaic does: the pipeline's SNR, which ``auto``
    compares with the validation table, is the same for both (within 0.5 dB), although the blur
    raises the per-pixel SNR by about 4 dB.  The neighbour-difference estimate read the blurred
    frames 9 dB higher (23.3 against 14.2 dB)."""
    import cv2
    from dataclasses import replace

    from receiver.pipeline import FrameDecoder

    cfg = SimConfig(link=LinkParams(18.904, 444.0), snr_db=15.0, source_rows=(0.05, 0.95), seed=9).keep_columns(48)
    frames = [f for f, _ in simulate_frames(cfg, 6)]
    blur = np.array([[0.25, 0.5, 0.25]], np.float32)
    blurred = [replace(f, image=cv2.filter2D(f.image, -1, blur, borderType=cv2.BORDER_REFLECT)) for f in frames]
    read = {}
    for name, fr in (("plain", frames), ("blurred", blurred)):
        dec = FrameDecoder(cfg.scene(), equalizer="auto", preprocess_config=NO_BINNING)  # 15 dB: 16 columns
        read[name] = [dec.decode(f).snr_db for f in fr][-1]
        pre = Preprocessor(cfg.scene(), NO_BINNING)
        est = noise_estimate(pre.process(fr[-1], cfg.scene().link).roi)
        if name == "blurred":
            assert est.per_pixel_db > read["plain"] + 3.0 and est.correlation[0] > 0.5, est
    assert abs(read["blurred"] - read["plain"]) < 0.5, read
