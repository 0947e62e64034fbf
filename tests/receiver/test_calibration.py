"""Exposure / chip-period / phase self-calibration."""

from __future__ import annotations

import numpy as np
import pytest

from receiver.phy import exposure as expo
from receiver.equalizers.calibration import ExposureCalibrator, measure_timing
from receiver.equalizers.mlse import MlseEqualizer
from receiver.phy.link import LinkParams
from receiver.frontend.binning import BinningConfig
from receiver.frontend.preprocess import PreprocessConfig, Preprocessor
from receiver.tools.simulate import SimConfig, Simulator

TS, TSYM = 18.904, 94.5
P = TSYM / TS


def row_signal(esr, n_bits, rng, snr_db=None, p=P):
    e = esr * P
    bits = rng.integers(0, 2, n_bits)
    chips = np.stack([1 - bits, bits], -1).ravel().astype(float)
    c0 = -rng.uniform(0, 2 * p)
    n_rows = int(n_bits * 2 * p + c0 - e) - 1
    s = 0.7 * expo.integrate_rows(chips, c0, p, np.arange(n_rows, dtype=float), e) + 0.05
    if snr_db is not None:
        s = s + np.sqrt(np.mean(s**2) / 10 ** (snr_db / 10)) / 4 * rng.standard_normal(n_rows)  # 16 columns
    return s, e, c0


def line_errors(sim, k, roi, res, edge=4):
    """Line-bit errors against the transmitted chip stream, skipping the 4 partly seen bits at each ROI edge."""
    tb = sim.row0_start_us(k) + (roi.row0 + res.bit_start_rows) * sim.ts
    u = (tb - sim.t0_us) / sim.chip_us
    iu = np.rint(u).astype(np.int64)
    n = res.bits.size - 2 * edge
    if n <= 0:
        return 0, 0
    if np.any(np.abs(u - iu) > 0.3) or np.any(iu % 2):  # timing lost: count a coin flip per bit
        return n // 2, n
    truth = sim.stream[(iu + 1) % sim.stream.size].astype(np.uint8)
    return int((truth[edge:-edge] != res.bits[edge:-edge]).sum()), n


@pytest.mark.parametrize("esr", [1.7, 4.7, 6.7])
def test_single_frame_measurement(esr):
    """One 1080-row frame: exact when noiseless; within 1.5 % at 10 dB from a declared value 10 % off."""
    rng = np.random.default_rng(int(esr * 10))
    y, e, c0 = row_signal(esr, 110, rng)
    fit = measure_timing(y, None, 1.1 * e, P)
    assert fit.exposure_rows == pytest.approx(e, rel=1e-4)
    assert fit.chip_period_rows == pytest.approx(P, rel=1e-5)
    d = (fit.chip_start - c0) / (2 * P)
    assert abs(d - round(d)) < 1e-3  # the phase, bit phase included
    y, e, _ = row_signal(esr, 110, rng, snr_db=10.0)
    fit = measure_timing(y, None, 0.9 * e, P)
    assert fit.exposure_rows == pytest.approx(e, rel=0.015)
    assert 0 < fit.exposure_se < 0.01 * e


def test_tracking_over_frames_and_restart():
    rng = np.random.default_rng(2)
    e_true = 4.7 * P
    cal = ExposureCalibrator(LinkParams(TS, 1.1 * e_true * TS, TSYM), search=0.0)
    assert cal.link.exposure_us == pytest.approx(1.1 * e_true * TS) and cal.estimate.confidence == 0.0
    sds = []
    for _ in range(6):
        y, _, _ = row_signal(4.7, 110, rng, snr_db=5.0)
        est = cal.update(y)
        sds.append(est.exposure_std_us)
    assert est.frames == 6 and sds[-1] < 0.6 * sds[0]
    assert est.exposure_us == pytest.approx(e_true * TS, rel=0.01)
    assert est.confidence > 0.5 and cal.link.exposure_us == est.exposure_us
    # the camera's exposure changes to ESR 3.3: after a few outlying frames the track restarts
    for _ in range(5):
        y, _, _ = row_signal(3.3, 110, rng, snr_db=5.0)
        est = cal.update(y)
    assert est.exposure_us == pytest.approx(3.3 * TSYM, rel=0.02)


def test_bad_input_keeps_the_estimate():
    cal = ExposureCalibrator(LinkParams(TS, 444.0, TSYM))
    est = cal.update(np.ones(20))
    assert est.frames == 0 and est.warnings and est.exposure_us == 444.0
    est = cal.update(np.full((500, 4), np.nan))
    assert est.frames == 0 and est.warnings
    with pytest.raises(ValueError, match="calibration input"):
        cal.update(np.zeros((3, 3, 3)))


def _run_sim(declared, calibrate, n_frames, snr_db, tx_ppm=0.0):
    cfg = SimConfig(snr_db=snr_db, channel="gray", seed=7, declared_exposure_us=declared,
                    crop_x=700, crop_width=200, tx_ppm=tx_ppm)
    sim = Simulator(cfg)
    # the ROI's own 16 columns: the 4 dB test needs its BER measurable (the column binning lifts it)
    pre = Preprocessor(cfg.scene(), PreprocessConfig(binning=BinningConfig(enabled=False)))
    cal = ExposureCalibrator(cfg.scene().link) if calibrate else None
    eq = MlseEqualizer(calibrator=cal)
    errors = bits = 0
    for k in range(n_frames):
        roi = pre.process(sim.render(k)).roi
        res = eq.detect(roi)
        e, n = line_errors(sim, k, roi, res)
        errors += e
        bits += n
    return errors, bits, cal, sim


def test_occ_sim_declared_exposure_10_percent_off():
    """occ-sim, ESR 4.7, 4 dB, declared 488.4 us for a true 444 us: the calibrated detector's BER stays
    within 2x of the correctly declared one (line bits, about 2,400 per case) and the exposure within 2 %.

    4 dB puts the line-bit BER near 2e-2 on occ-sim frames, whose delivered SNR includes clipping and
    quantisation (measured once: 44 / 2,395 declared right, 55 / 2,394 calibrated, 116 / 2,400 not)."""
    n_frames = 30
    snr = 4.0
    err_ok, n_ok, _, _ = _run_sim(None, False, n_frames, snr)
    err_cal, n_cal, cal, _ = _run_sim(444.0 * 1.1, True, n_frames, snr)
    err_raw, n_raw, _, _ = _run_sim(444.0 * 1.1, False, n_frames, snr)
    assert min(n_ok, n_cal) >= 2_300
    assert 10 <= err_ok <= 0.05 * n_ok  # BER measurable: around 1e-2 at this SNR
    assert abs(cal.estimate.exposure_us / 444.0 - 1) < 0.02
    assert err_cal / n_cal <= 2 * err_ok / n_ok
    assert err_raw / n_raw > err_cal / n_cal  # the 10 % error does hurt without calibration


def test_occ_sim_chip_period_from_a_drifting_transmitter():
    """A transmitter clock 0.3 % fast: the chip period is recovered to 0.1 % (a third of the offset;
    single-frame fits scatter by about 2e-4 relative), packets still decode."""
    err, n, cal, sim = _run_sim(None, True, 10, 20.0, tx_ppm=3000.0)
    p_true = sim.chip_us / sim.ts
    assert cal.estimate.chip_period_rows == pytest.approx(p_true, rel=1e-3)
    assert abs(cal.estimate.chip_period_rows - p_true) < 0.5 * abs(cal.declared.rows_per_chip - p_true)
    assert n > 400 and err == 0
