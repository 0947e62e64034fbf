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



@pytest.mark.slow
def test_held_frames_give_a_flickering_scene_its_fall_off_from_the_start(tmp_path):
    """Other camera model, IMX219 1080p, 760 us, the ambient light flickering at 100 Hz (full depth), 20 dB.
    One frame's level carries that frame's flicker, and the fall-off fitted to it in the first frames
    followed part of it (by 28 % of the fall-off here), which lost packets there; the light averaged over
    frames has it averaged out.  So the daemon's start-up hold (``prime``) keeps the held frames'
    averaged level when the flicker was taken out of most of them (with the ambient correction off, no
    pattern is kept: it returns 0), and the first frame's fall-off is then within 6 % of the one 40
    frames converge to."""
    from benchmarks.other_camera import OtherCamera
    from receiver.frontend.preprocess import Preprocessor
    from receiver.io.capture import open_capture
    from receiver.phy.framing import Framing
    from receiver.phy.sensors import SENSORS

    mode = SENSORS["imx219-1080p"]
    OtherCamera(mode.row_period_us, 760.0, mode.exposure_step_us, 20.0, Framing(data_bits=18), seed=52,
                flicker=1.0).write(tmp_path, 40, "imx219-1080p")
    frames = list(open_capture(tmp_path))
    scene = open_capture(tmp_path).scene

    def first_profile(pre):
        r = pre.process(frames[0])
        assert r.roi is not None and pre._geometry is not None
        return r.roi.row0, pre._geometry[3]

    ref = Preprocessor(scene)
    for f in frames:
        ref.process(f)  # (the default preprocessing: the reference is the converged fall-off)
    r = ref.process(frames[-1])
    assert r.roi is not None and ref._geometry is not None
    row0, converged = r.roi.row0, ref._geometry[3]

    def off(pre):
        a, prof = first_profile(pre)
        lo, hi = max(a, row0), min(a + prof.size, row0 + converged.size)
        q = prof[lo - a : hi - a] / converged[lo - row0 : hi - row0]
        return float(np.max(np.abs(q / np.mean(q) - 1.0)))

    # the ambient pattern's correction off: this is the flicker's own reason to keep the held frames' level
    # (with it on, the pattern the texture makes stands out here too and keeps the same level)
    no_pattern = PreprocessConfig()
    no_pattern = replace(no_pattern, ambient=replace(no_pattern.ambient, enabled=False))
    cold = Preprocessor(scene, no_pattern)
    primed = Preprocessor(scene, no_pattern)
    assert primed.prime(frames[:16]) == 0  # no ambient pattern kept
    cold_off, primed_off = off(cold), off(primed)
    assert cold_off > 0.2  # 0.28 on this tree
    assert primed_off < 0.06  # 0.04: 16 frames' average against 40 frames'
    assert primed_off < cold_off / 4


def test_once_found_the_flicker_is_followed_below_the_bar_to_find_it():
    """At half depth and long exposures the flicker's chi-square wanders about the bar that finds it (13-41
    on the other camera model at ESR 8, where leaving those frames uncorrected lost 6 packets of 70, and
    following them lost 1).  A room light does not stop between frames: once found, it is taken out
    while the chi-square stays above a quarter of the bar, and dropped at the first frame below."""
    weak = [_rows(s) + _sine(100.0, 0.06, s) for s in range(20)]  # chi-square 11-28 here
    fresh = FlickerFit()
    assert all(fresh.fit(y, LIT, 0, TS, 5.0) is None for y in weak)  # under the bar: not found alone
    fit = FlickerFit()
    assert fit.fit(_rows(99) + _sine(100.0, 0.1, 0.3), LIT, 0, TS, 5.0) is not None and fit.acting
    lo, hi = LIT
    for s, y in enumerate(weak):
        got = fit.fit(y, LIT, 0, TS, 5.0)
        want = _sine(100.0, 0.06, s)
        assert got is not None and fit.acting
        assert np.sqrt(np.mean((got - want)[lo:hi] ** 2)) < 0.5 * np.sqrt(np.mean(want[lo:hi] ** 2))
    assert fit.fit(_rows(50), LIT, 0, TS, 5.0) is None and not fit.acting  # the light went steady
    assert fit.fit(weak[0], LIT, 0, TS, 5.0) is None  # and the bar is the finding one again


def _textured(k: int, depth: np.ndarray, amp: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """Frame ``k``: data plus a 100 Hz flicker of depth ``depth`` over the rows, its phase a third of a
    period on from the frame before (30 fps); returns the row signal and the flicker in it."""
    flick = depth * _sine(100.0, amp, 2 * math.pi * k / 3 + 0.4)
    return _rows(1000 + k) + flick, flick


def test_the_flickers_depth_over_the_rows_is_measured_over_frames():
    """Ambient light on a textured scene flickers more where there is more of it: a depth that varies
    0.5-1.5 over the rows (a feature every 120 rows), the flicker about as large as the data (as at ESR 8
    on the other camera model).  The plain sinusoid leaves the depth's variation in every frame; the depth
    measured over the frames takes out most of it: over frames 40-59 the error is 0.019 against 0.050."""
    rows = np.arange(ROWS)
    depth = 1.0 + 0.5 * np.sin(2 * math.pi * rows / 120.0)
    lo, hi = LIT
    shaped, plain = FlickerFit(), FlickerFit(FlickerConfig(depth_memory=0))
    err_s, err_p = [], []
    for k in range(60):
        y, want = _textured(k, depth)
        a, b = shaped.fit(y, LIT, 0, TS, 5.0, columns=7), plain.fit(y, LIT, 0, TS, 5.0, columns=7)
        assert a is not None and b is not None
        if k >= 40:
            err_s.append(np.sqrt(np.mean((a - want)[lo:hi] ** 2)))
            err_p.append(np.sqrt(np.mean((b - want)[lo:hi] ** 2)))
    assert np.mean(err_s) < 0.5 * np.mean(err_p)
    # the ROI moves to other columns, whose ambient light is another: the depth starts again
    y, want = _textured(60, depth)
    assert shaped.fit(y, LIT, 0, TS, 5.0, columns=40) is not None
    assert shaped.depth._frames == 1.0


def test_a_flicker_of_even_depth_stays_a_plain_sinusoid():
    """Without texture the measured depth is noise around 1: it does not stand out of its noise, and the
    correction is the plain sinusoid's (60 frames of 960 lit rows)."""
    even = np.ones(ROWS)
    lo, hi = LIT
    shaped, plain = FlickerFit(), FlickerFit(FlickerConfig(depth_memory=0))
    used = 0
    for k in range(60):
        y, want = _textured(k, even)
        a, b = shaped.fit(y, LIT, 0, TS, 5.0), plain.fit(y, LIT, 0, TS, 5.0)
        assert a is not None and b is not None
        used += not np.array_equal(a, b)
        assert np.sqrt(np.mean((a - want)[lo:hi] ** 2)) <= 1.1 * np.sqrt(np.mean((b - want)[lo:hi] ** 2)) + 1e-4
    assert used <= 6, used


@pytest.mark.slow
def test_a_static_pattern_is_found_under_flickering_light(tmp_path):
    """Other camera model, IMX219 1080p, 760 us, a texture over the source at 15 % of the LED's peak and the
    room light flickering at 100 Hz (full depth), 20 dB, 24 frames.  The flicker moves from frame to frame,
    and while the ambient average took the frames with it, the rows' variance over frames it adds hid the
    static texture from the pattern's gate (its ratio stayed under 2; 3.4-8.2 with steady light), and 48
    of 90 packets were lost in 40 frames.  The average now takes each frame less its fitted flicker."""
    from benchmarks.other_camera import OtherCamera
    from receiver.frontend.preprocess import Preprocessor
    from receiver.io.capture import open_capture
    from receiver.phy.framing import Framing
    from receiver.phy.sensors import SENSORS

    mode = SENSORS["imx219-1080p"]
    OtherCamera(mode.row_period_us, 760.0, mode.exposure_step_us, 20.0, Framing(data_bits=18), seed=62,
                flicker=1.0, texture=0.15).write(tmp_path, 24, "imx219-1080p")
    cap = open_capture(tmp_path)
    pre = Preprocessor(cap.scene)
    flickered = 0
    for frame in cap:
        r = pre.process(frame)
        flickered += pre.flicker.last is not None
    assert flickered >= 20  # the flicker is found and taken out
    assert pre.ambient.acting and r.ambient is not None and r.ambient.ratio >= 2.5


def test_the_log_says_when_flicker_is_taken_out(tmp_path, caplog):
    """The receiver is not silent about what it does to the frames: the log says once when the room
    light's flicker is found and taken out (its rate and depth), and nothing on a steady scene."""
    import logging

    from benchmarks.other_camera import OtherCamera
    from receiver.io.capture import open_capture
    from receiver.phy.framing import Framing
    from receiver.phy.sensors import SENSORS

    mode = SENSORS["imx219-1080p"]
    for flicker, name in ((1.0, "flicker"), (0.0, "steady")):
        d = tmp_path / name
        OtherCamera(mode.row_period_us, 560.0, mode.exposure_step_us, 20.0, Framing(data_bits=18), seed=48,
                    flicker=flicker).write(d, 8, "imx219-1080p")
        cap = open_capture(d)
        dec = FrameDecoder(cap.scene, equalizer="mlse")
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="occ-rx"):
            for frame in cap:
                dec.decode(frame)
        said = [r.getMessage() for r in caplog.records if "flicker" in r.getMessage()]
        if flicker:
            assert len(said) == 1 and "flickers at 100 Hz" in said[0], said
        else:
            assert said == []
