"""Mains flicker of the ambient light (receiver/frontend/flicker.py): fitted per frame at 100 or 120 Hz
in the rows' time, taken out only where it stands out of the data."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from receiver.frontend.flicker import FlickerConfig, FlickerFit
from receiver.frontend.preprocess import PreprocessConfig
from receiver.phy.exposure import integrate_rows
from receiver.phy.manchester import encode
from receiver.pipeline import FrameDecoder
from tests.receiver.other_camera_support import decode_other_camera

TS = 18.904  # us a row
ROWS = 1000
LIT = (20, 980)


def _rows(seed: int, exposure_us: float = 560.0) -> np.ndarray:
    """One frame's compensated row signal: random Manchester data through the exposure integral, level 1."""
    rng = np.random.default_rng(seed)
    chips = encode(rng.integers(0, 2, 200)).astype(np.float64)
    y = integrate_rows(chips, -rng.uniform(0, 189.0), 94.5, np.arange(ROWS) * TS, exposure_us)
    return 2.0 * y + rng.normal(0, 0.02, ROWS)


def _sine(rate: float, amp: float, phase: float) -> np.ndarray:
    return amp * np.sin(2 * math.pi * rate * 1e-6 * TS * np.arange(ROWS) + phase)


def test_a_steady_scene_is_left_alone():
    fit = FlickerFit()
    assert all(fit.fit(_rows(s), LIT, 0, TS, 5.0) is None for s in range(40))


@pytest.mark.parametrize("rate", [100.0, 120.0])
def test_the_flicker_is_found_and_taken_out(rate):
    fit = FlickerFit()
    for seed in range(10):
        want = _sine(rate, 0.1, seed)
        got = fit.fit(_rows(seed) + want, LIT, 0, TS, 5.0)
        assert got is not None and fit.last is not None and fit.last[0] == rate
        lo, hi = LIT
        err = got[lo:hi] - want[lo:hi]
        assert np.sqrt(np.mean(err ** 2)) < 0.2 * np.sqrt(np.mean(want[lo:hi] ** 2))


def test_too_short_a_span_or_a_disabled_fit_does_nothing():
    fit = FlickerFit(FlickerConfig(min_periods=0.5))
    y = _rows(1) + _sine(100.0, 0.1, 0.0)
    assert fit.fit(y, (0, 200), 0, TS, 5.0) is None  # 200 rows, 3.8 ms: 0.38 of a 100 Hz period
    assert FlickerFit(FlickerConfig(enabled=False)).fit(y, LIT, 0, TS, 5.0) is None
    bad = y.copy()
    bad[500] = np.nan
    assert fit.fit(bad, LIT, 0, TS, 5.0) is None  # never a NaN into the correction


@pytest.mark.slow
def test_room_light_flicker_on_the_other_camera(tmp_path):
    """Other camera model, IMX219 1080p, 760 us (ESR 8.0), the ambient light (2-8 % of the LED's peak)
    flickering at 100 Hz with full depth, 20 dB, 40 frames (1,584 data bits), mlse frame by frame: without
    the fit it loses more than a third of the packets (513 errors, 3 false packets on this tree); with it,
    a twentieth of the errors.  Not all: next to the 4-bit null a few packets still come out with a
    wrong bit (4 of 88 here; docs/other_camera.md, finding 10)."""

    def decoder(on: bool):
        def make(scene):
            cfg = PreprocessConfig()
            cfg = replace(cfg, flicker=replace(cfg.flicker, enabled=on))
            return FrameDecoder(scene, equalizer="mlse", calibrate_every=30, preprocess_config=cfg)
        return make

    on, _, _ = decode_other_camera(tmp_path / "on", "imx219-1080p", 760.0, seed=0, frames=40, decoder=decoder(True),
                                   flicker=1.0)
    off, _, _ = decode_other_camera(tmp_path / "off", "imx219-1080p", 760.0, seed=0, frames=40,
                                    decoder=decoder(False), flicker=1.0)
    assert on.bits >= 1500 and on.bits == off.bits
    assert off.missed > on.packets // 3
    assert on.errors < off.errors / 10 and on.missed <= 6 and on.false_packets == 0


def test_a_steady_scene_is_fitted_every_idle_every_frames_and_flicker_is_found_soon():
    fit = FlickerFit(FlickerConfig(idle_every=4, steady_frames=8))
    fitted = []
    for k in range(20):
        if fit.due():
            fitted.append(k)
            assert fit.fit(_rows(k), LIT, 0, TS, 5.0) is None
    assert fitted == [0, 1, 2, 3, 4, 5, 6, 7, 11, 15, 19]  # 8 steady fits, then every 4th frame
    # the lights come on at frame 20: found by frame 23 at the latest, then fitted every frame
    found = []
    for k in range(20, 32):
        if fit.due() and fit.fit(_rows(k) + _sine(100.0, 0.1, k), LIT, 0, TS, 5.0) is not None:
            found.append(k)
    assert found and found[0] <= 23 and found == list(range(found[0], 32))

