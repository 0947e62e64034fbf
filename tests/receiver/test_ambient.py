"""A static ambient pattern over the source (receiver/frontend/ambient.py): measured over the frames
before each one, taken out only where it stands out of the average's noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from receiver.frontend.ambient import AmbientConfig, AmbientPattern
from receiver.frontend.binning import BinningConfig
from receiver.frontend.preprocess import PreprocessConfig
from receiver.pipeline import FrameDecoder
from tests.receiver.other_camera_support import decode_other_camera

H = 600
LIT = (50, 550)


def _frames(n: int, pattern: float, seed: int = 0):
    """Per-row levels of ``n`` frames: a fall-off, random data (a new phase each frame), a static pattern."""
    rng = np.random.default_rng(seed)
    r = np.arange(H)
    falloff = 0.6 + 0.3 * np.cos((r - H / 2) / H * 2.0)
    texture = pattern * np.sin(r / 13.0) * np.cos(r / 41.0)
    for _ in range(n):
        data = 0.5 + 0.1 * np.sign(np.sin(r / 5.0 + rng.uniform(0, 2 * np.pi)))
        yield falloff * data + texture + rng.normal(0, 0.01, H), falloff * 0.5, texture


def _run(amb: AmbientPattern, n: int, pattern: float):
    out = []
    for level, profile, texture in _frames(n, pattern):
        c = amb.correction(H, 100, 0, LIT, 0.0, profile)
        amb.update(level, 100)
        out.append((c, texture / profile))
    return out


def test_a_static_pattern_is_found_and_taken_out():
    res = _run(AmbientPattern(), 40, 0.12)
    assert all(c.offset is None for c, _ in res[:4])  # fewer than min_frames averaged: nothing acts
    c, want = res[-1]
    assert c.offset is not None and c.ratio > 10 and 35 <= c.frames <= 39  # measured at most 4 frames ago
    lo, hi = LIT
    want = want[lo:hi] - want[lo:hi].mean()
    err = c.offset[lo:hi] - want
    # the pattern's rms is about 0.14 of the compensated level; what is left is the data's residue
    assert np.sqrt(np.mean(err ** 2)) < 0.25 * np.sqrt(np.mean(want ** 2))
    assert not c.offset[:lo].any() and not c.offset[hi:].any()  # the dark rows are left alone


def test_no_pattern_leaves_the_frames_alone():
    res = _run(AmbientPattern(), 60, 0.0)
    assert all(c.offset is None for c, _ in res)
    assert max(c.ratio for c, _ in res) < AmbientConfig().ratio


def test_the_correction_uses_only_earlier_frames():
    amb = AmbientPattern(AmbientConfig(refresh=1))
    frames = list(_frames(10, 0.12))
    for level, _, _ in frames[:9]:
        amb.update(level, 100)
    profile = frames[9][1]
    before = amb.correction(H, 100, 0, LIT, 0.0, profile)
    again = amb.correction(H, 100, 0, LIT, 0.0, profile)  # asking twice changes nothing
    assert before.offset is not None and np.array_equal(before.offset, again.offset)
    amb.update(frames[9][0] + 5.0, 100)  # a wild frame moves the average only after it
    after = amb.correction(H, 100, 0, LIT, 0.0, profile)
    assert after.frames == 10 and after.ratio != before.ratio


def test_a_correction_is_measured_again_after_refresh_frames():
    amb = AmbientPattern(AmbientConfig(refresh=3))
    frames = list(_frames(40, 0.12))
    profile = frames[0][1]
    for level, _, _ in frames[:10]:
        amb.update(level, 100)
    assert amb.correction(H, 100, 0, LIT, 0.0, profile).frames == 10
    amb.update(frames[10][0], 100)
    assert amb.correction(H, 100, 0, LIT, 0.0, profile).frames == 11  # a young average: every frame
    for level, _, _ in frames[11:32]:
        amb.update(level, 100)
    first = amb.correction(H, 100, 0, LIT, 0.0, profile)
    assert first.frames == 32
    amb.update(frames[32][0], 100)
    again = amb.correction(H, 100, 0, LIT, 0.0, profile)  # within refresh frames: the same measurement
    assert again.frames == 32 and np.array_equal(again.offset, first.offset)
    amb.update(frames[33][0], 100)
    assert amb.correction(H, 100, 0, LIT, 0.0, profile).frames == 32
    amb.update(frames[34][0], 100)
    assert amb.correction(H, 100, 0, LIT, 0.0, profile).frames == 35  # 3 frames on: measured again
    # a fall-off fitted again divides the same pattern anew (it is kept in linear light)
    other = profile * 1.1
    amb.update(frames[35][0], 100)
    moved = amb.correction(H, 100, 0, LIT, 0.0, other)
    assert moved.frames == 35
    lo, hi = LIT
    same = amb.correction(H, 100, 0, LIT, 0.0, profile)
    assert np.allclose(moved.offset[lo:hi] * 1.1, same.offset[lo:hi], rtol=1e-5)


def test_the_roi_may_move_a_little_and_keep_its_average():
    amb = AmbientPattern()
    for level, _, _ in _frames(8, 0.05):
        amb.update(level, 100)
    assert amb.correction(H, 103, 0, LIT, 0.0, np.full(H, 0.3)).frames == 8
    assert amb.correction(H, 100 + AmbientConfig().max_shift + 1, 0, LIT, 0.0, np.full(H, 0.3)).frames == 0
    assert amb.correction(H + 1, 100, 0, LIT, 0.0, np.full(H, 0.3)).frames == 0  # another frame height


def test_unusable_rows_do_not_poison_the_average():
    amb = AmbientPattern()
    for k, (level, profile, _) in enumerate(_frames(12, 0.12)):
        if k % 3 == 0:
            level = level.copy()
            level[200:220] = np.nan
        amb.update(level, 100)
    c = amb.correction(H, 100, 0, LIT, 0.0, profile)
    assert c.offset is not None and np.isfinite(c.offset).all() and c.frames == 12
    # the rows missing from 4 frames counted as the average there: their pattern is still the pattern's
    assert np.abs(c.offset[200:220]).max() < 2 * np.abs(c.offset[LIT[0]:LIT[1]]).max()


def test_disabled_does_nothing():
    amb = AmbientPattern(AmbientConfig(enabled=False))
    res = _run(amb, 20, 0.05)
    assert all(c.offset is None and c.frames == 0 for c, _ in res)


@pytest.mark.slow
def test_a_textured_diffuser_on_the_other_camera(tmp_path):
    """Other camera model, IMX219 1080p, 660 us (ESR 7.0), background texture over the source at 30 % of
    the LED's peak, 20 dB, 40 frames (1,440 data bits from the 5th frame on), mlse, frame by frame without
    priming: without the correction it loses more than half the packets (the pattern is larger than the
    data's swing); with it, at most 2 of the 80 from the 5th frame on (the first frames have no average
    yet: the daemon's priming is tested below)."""

    def decoder(ambient: bool):
        def make(scene):
            # the ROI's own 16 columns: binned (as mlse's scenes are), 8 columns' texture averages into each
            # and the pattern no longer defeats the detector without the correction (test_binning.py)
            cfg = replace(PreprocessConfig(), binning=BinningConfig(enabled=False))
            cfg = replace(cfg, ambient=replace(cfg.ambient, enabled=ambient))
            return FrameDecoder(scene, equalizer="mlse", preprocess_config=cfg)
        return make

    on, _, _ = decode_other_camera(tmp_path / "on", "imx219-1080p", 660.0, seed=0, frames=40, decoder=decoder(True),
                                   texture=0.3, from_frame=4)
    off, _, _ = decode_other_camera(tmp_path / "off", "imx219-1080p", 660.0, seed=0, frames=40,
                                    decoder=decoder(False), texture=0.3, from_frame=4)
    assert on.bits >= 1400 and on.bits == off.bits
    assert off.missed > on.packets // 2  # the pattern defeats the detector
    assert on.missed <= 2 and on.false_packets == 0 and on.packet_errors == 0  # (1 of 80 on this tree)


def test_the_averages_noise_is_what_it_says():
    """On frames of pure noise (no pattern) the measured pattern's power is the average's own noise: the
    ratio is about 1, before and after the sums are halved (at 64 frames' weight)."""
    rng = np.random.default_rng(5)
    amb = AmbientPattern(AmbientConfig(refresh=1))
    profile = np.ones(H)
    ratios = {}
    for k in range(1, 201):
        amb.update(1.0 + rng.normal(0, 0.1, H), 100)
        if k in (10, 40, 64, 65, 200):
            ratios[k] = amb.correction(H, 100, 0, (0, H), 0.0, profile).ratio
    assert all(0.75 < r < 1.3 for r in ratios.values()), ratios


def test_the_gate_does_not_flap():
    """Once acting, the correction goes on while the ratio stays above keep_ratio (below ratio)."""
    amb = AmbientPattern(AmbientConfig(ratio=4.0, keep_ratio=2.0))
    res = _run(amb, 40, 0.12)
    opened = next(k for k, (c, _) in enumerate(res) if c.offset is not None)
    assert all(c.offset is not None for c, _ in res[opened:])
    # a scene whose ratio lies between the two thresholds: shut when starting, open when already acting
    mid = AmbientPattern(AmbientConfig(ratio=1e9, keep_ratio=2.0, refresh=1))
    frames = list(_frames(21, 0.12))
    for level, profile, _ in frames[:20]:
        mid.update(level, 100)
    assert mid.correction(H, 100, 0, LIT, 0.0, profile).offset is None
    mid.acting = True
    mid.update(frames[20][0], 100)
    assert mid.correction(H, 100, 0, LIT, 0.0, profile).offset is not None


def test_priming_fills_the_average_once(tmp_path):
    """FrameDecoder.prime puts a stream's first frames into the average; decoding them does not count them
    again, and only the two averages (ambient, light profile) move."""
    from benchmarks.other_camera import OtherCamera
    from receiver.io.capture import open_capture
    from receiver.phy.framing import Framing
    from receiver.phy.sensors import SENSORS

    mode = SENSORS["imx219-1080p"]
    OtherCamera(mode.row_period_us, 660.0, mode.exposure_step_us, 20.0, Framing(data_bits=18), seed=3,
                texture=0.3).write(tmp_path, 10, "imx219-1080p")
    cap = open_capture(tmp_path)
    frames = list(cap)
    # the ROI's own 16 columns (binned, the texture averaged over 8 times the columns stands out of the young
    # average less, and the test's 8 frames are not enough for it)
    dec = FrameDecoder(cap.scene, equalizer="mlse", preprocess_config=PreprocessConfig(binning=BinningConfig(enabled=False)))
    assert dec.prime(frames[:8]) == 8
    # the two averages, and nothing else of the preprocessor (no ROI columns chosen yet)
    assert dec.preprocessor.ambient.frames_seen == 8 and dec.preprocessor._level_frames == 8
    assert dec.preprocessor._col0 is None
    first = dec.decode(frames[0])
    assert dec.preprocessor.ambient.frames_seen == 8  # frame 0 was in it already
    assert first.packets  # the pattern is taken out of the very first frame
    for f in frames[1:]:
        dec.decode(f)
    assert dec.preprocessor.ambient.frames_seen == 10


@pytest.mark.slow
def test_the_daemon_holds_a_streams_first_frames_to_prime(tmp_path):
    """occ-rx --replay (the daemon) on a textured diffuser (other camera model, IMX219, 660 us, texture 30 %,
    20 dB, 16 frames, about 630 data bits): the first frames are held, primed and decoded in order, so
    their packets are not lost; the log says the pattern is taken out."""
    import json
    import subprocess
    import sys

    from benchmarks.other_camera import OtherCamera
    from receiver.phy.framing import Framing
    from receiver.phy.sensors import SENSORS
    from receiver.tools.scoring import score_packets

    mode = SENSORS["imx219-1080p"]
    OtherCamera(mode.row_period_us, 660.0, mode.exposure_step_us, 20.0, Framing(data_bits=18), seed=0,
                texture=0.3).write(tmp_path, 16, "imx219-1080p")
    proc = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.strip()]
    frames = [x["frame"] for x in lines]
    assert frames == sorted(frames)  # the JSON lines stay in frame order (docs/spec.md)
    truth = json.loads((tmp_path / "truth.json").read_text())
    s = score_packets(truth["packets"], lines, 10.0, set(truth["payloads"]))
    assert s.bits >= 550 and s.missed == 0 and s.false_packets == 0 and s.ber == 0.0
    assert "static pattern over the source" in proc.stderr


def test_data_locked_to_the_frame_rate_is_not_taken_for_a_pattern():
    """A waveform that lands on the same rows in every frame (a square wave or a repeated message whose
    period divides the frame time) stands out of the average's noise as a pattern would; the rows'
    variance over frames tells it apart: it is left in."""
    amb = AmbientPattern()
    rng = np.random.default_rng(1)
    r = np.arange(H)
    profile = np.full(H, 0.5)
    static = 0.5 + 0.1 * np.sign(np.sin(r / 5.0))  # the same phase every frame
    for _ in range(20):
        amb.update(static + rng.normal(0, 0.01, H), 100)
    c = amb.correction(H, 100, 0, LIT, 0.0, profile)
    assert c.ratio > 100 and c.static and c.offset is None
