"""The paper's synthetic training generator (Section 4.1)."""

from __future__ import annotations

import numpy as np
import pytest

from receiver.phy import exposure
from receiver.phy.link import LinkParams
from trainer.generator import GeneratorConfig, waveforms, generate

CLEAN = (300.0, 300.0)  # noise 150 dB below the signal: the clean image to float32 precision


def test_shapes_dtypes_ranges():
    cfg = GeneratorConfig(snr_db=CLEAN)
    x, y = generate(cfg, 64, seed=0)
    assert x.shape == y.shape == (64, 1, 256, 16)
    assert x.dtype == y.dtype == np.float32
    # X: min-max normalised then compressed by 0.5, constant across the 16 columns
    np.testing.assert_allclose(x.min(axis=(1, 2, 3)), 0.0, atol=1e-6)
    np.testing.assert_allclose(x.max(axis=(1, 2, 3)), 0.5, atol=1e-6)
    np.testing.assert_allclose(np.ptp(x, axis=3), 0.0, atol=1e-6)
    # Y: chip levels 0/1, both present, constant across columns
    assert set(np.unique(y).tolist()) == {0.0, 1.0}
    assert np.all(np.ptp(y, axis=3) == 0)


def test_target_is_the_chips_and_input_is_their_exposure():
    """X is the normalised exposure-filtered version of Y's chips (checked by re-filtering)."""
    cfg = GeneratorConfig(snr_db=CLEAN)
    ts, sym, exp = cfg.ticks
    assert (ts, sym, exp) == (189, 945, 4440)
    rng = np.random.default_rng(11)
    chips, rows, _ = waveforms(cfg, 8, rng)
    x, y = generate(cfg, 8, seed=11)
    at_row_start = np.take_along_axis(chips, (rows // sym).astype(int), axis=1)  # chip at each row's start
    np.testing.assert_array_equal(y[:, 0, :, 0], at_row_start)
    raw = exposure.integrate_rows(chips, 0.0, sym, rows, exp)
    norm = (raw - raw.min(1, keepdims=True)) / np.ptp(raw, 1, keepdims=True) * 0.5
    np.testing.assert_allclose(x[:, 0, :, 0], norm, atol=1e-6)
    # a chip lasts t_sym / Ts = 5 rows: the target's runs are 5 rows long (10 for two equal chips)
    edges = np.flatnonzero(np.diff(y[0, 0, :, 0]))
    assert set(np.diff(edges).tolist()) <= {4, 5, 6, 9, 10, 11}


def test_deterministic_and_seeds_differ():
    cfg = GeneratorConfig(snr_db=(0.0, 20.0))
    a, b, c = generate(cfg, 16, seed=3), generate(cfg, 16, seed=3), generate(cfg, 16, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0]) and not np.array_equal(a[1], c[1])


def _noise(cfg: GeneratorConfig, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(noisy, clean) with the same seed: the random draws are identical up to the noise's scale."""
    noisy, _ = generate(cfg, n, seed)
    clean, _ = generate(GeneratorConfig(**{**cfg.__dict__, "snr_db": CLEAN}), n, seed)
    return noisy[:, 0].astype(np.float64), clean[:, 0].astype(np.float64)


@pytest.mark.parametrize("snr", [0.0, 10.0])
def test_normalised_domain_snr(snr):
    noisy, clean = _noise(GeneratorConfig(snr_db=(snr, snr)), 200, seed=5)
    n = noisy - clean
    measured = 10 * np.log10(np.mean(clean**2, axis=(1, 2)) / np.mean(n**2, axis=(1, 2)))
    assert abs(np.mean(measured) - snr) < 0.1  # 200 images x 4,096 pixels
    assert np.std(measured) < 0.3


def test_camera_domain_snr():
    cfg = GeneratorConfig(snr_db=(10.0, 10.0), snr_domain="camera")
    noisy, clean = _noise(cfg, 200, seed=6)
    chips, rows, sym = waveforms(cfg, 200, np.random.default_rng(6))
    raw = exposure.integrate_rows(chips, 0.0, sym, rows, cfg.ticks[2])  # linear light, DC included
    gain = np.ptp(raw, axis=1) / cfg.compression  # normalised units -> camera units
    sigma_cam = np.std(noisy - clean, axis=(1, 2)) * gain
    measured = 10 * np.log10(np.mean(raw**2, axis=1) / sigma_cam**2)
    assert abs(np.mean(measured) - 10.0) < 0.1


@pytest.mark.parametrize("exp_us,offset_db", [(161.0, 0.0), (444.0, 9.8), (633.0, 12.8)])
def test_domain_offset_matches_spec(exp_us, offset_db):
    """docs/spec.md section 1: normalised SNR = camera SNR minus ~0.0 / 9.8 / 12.8 dB (median of windows)."""
    cfg = GeneratorConfig(link=LinkParams(exposure_us=exp_us), snr_db=(20.0, 20.0), snr_domain="camera")
    noisy, clean = _noise(cfg, 300, seed=7)
    normalised = 10 * np.log10(np.mean(clean**2, axis=(1, 2)) / np.mean((noisy - clean) ** 2, axis=(1, 2)))
    assert abs(20.0 - np.median(normalised) - offset_db) < 1.0


def test_config_validation():
    with pytest.raises(ValueError, match="snr_domain"):
        GeneratorConfig(snr_domain="db")
    with pytest.raises(ValueError, match="reversed"):
        GeneratorConfig(snr_db=(10.0, 0.0))
    with pytest.raises(ValueError, match="positive"):
        GeneratorConfig(rows=0)
