"""The default path decodes a scene whose declared exposure is 20 % off either way (issue 12, item 4):
the default settings (auto, --calibrate-every 30) measure the true exposure from the first frames."""

from __future__ import annotations

import logging

import pytest

from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.service.config import load_settings
from receiver.service.stages import default_decoder_factory
from receiver.tools.scoring import score_packets
from receiver.tools.simulate import SimConfig, simulate_frames


@pytest.mark.parametrize("true_us, factor", [(444.0, 0.8), (444.0, 1.2), (633.0, 0.8), (633.0, 1.2), (185.0, 0.8), (185.0, 1.2)])
def test_default_path_with_the_declared_exposure_20_percent_off(true_us, factor, caplog):
    caplog.set_level(logging.INFO, logger="occ-rx")
    cfg = SimConfig(link=LinkParams(exposure_us=true_us), declared_exposure_us=round(true_us * factor, 1),
                    framing=Framing(data_bits=18), snr_db=20.0, source_rows=(0.05, 0.95),
                    seed=int(true_us * factor)).keep_columns(32)
    # a replay's defaults (a live camera's calibration runs on a worker thread: its first frames decode with
    # the declared exposure until the first measurement is published, test_background_calibration_...)
    settings, _ = load_settings({"replay": "capture"}, None, env={})
    assert settings.equalizer == "auto" and settings.calibrate_every == 30
    dec = default_decoder_factory(cfg.scene(), settings)
    assert not dec.calibrate_in_background
    truth, got = [], []
    for frame, tr in simulate_frames(cfg, 40):
        res = dec.decode(frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
    s = score_packets(truth, got)
    # 18 data bits a packet, about 90 packets: 1,600 bits
    assert s.bits >= 1_600, s.describe()
    assert s.ber <= 1e-3 and s.false_packets == 0, f"{s.describe()}, missed {s.missed}"
    assert abs(res.exposure_us / true_us - 1) < 0.01  # decoded with the measured exposure, not the declared


def test_background_calibration_never_holds_a_frame_and_converges_like_the_synchronous_one():
    # the live path: a measurement runs on a worker thread; the frame that started it decodes with what was
    # known before (the declared exposure), and once the worker has published, frames use the estimate
    from receiver.equalizers.calibration import BackgroundCalibration
    from receiver.pipeline import FrameDecoder

    true_us = 444.0
    cfg = SimConfig(link=LinkParams(exposure_us=true_us), declared_exposure_us=355.2, framing=Framing(data_bits=18),
                    snr_db=20.0, source_rows=(0.05, 0.95), seed=7).keep_columns(32)
    frames = [f for f, _ in simulate_frames(cfg, 12)]
    # mlse: an equalizer that reads the exposure, so that the measured one pays (pipeline.CalibrationGate)
    sync = FrameDecoder(cfg.scene(), equalizer="mlse", calibrate_every=30)
    bg = FrameDecoder(cfg.scene(), equalizer="mlse", calibrate_every=30, calibrate_in_background=True)
    first_sync, first_bg = sync.decode(frames[0]), bg.decode(frames[0])
    assert first_sync.calibration["frames"] == 1  # the synchronous one measured frame 0 before decoding it
    assert first_bg.calibration["frames"] == 0 and first_bg.exposure_us == 355.2  # the live one did not wait
    cal = bg._calibrator
    assert isinstance(cal, BackgroundCalibration) and cal.wait()
    for f in frames[1:]:
        r_bg = bg.decode(f)
        cal.wait()  # in a test, let each measurement finish (a camera would not wait)
        r_sync = sync.decode(f)
    assert cal.measured == 3 and cal.skipped == 0  # the warm-up frames 0-2; then every 30th (none yet)
    assert abs(r_bg.exposure_us / true_us - 1) < 0.01 and abs(r_sync.exposure_us / true_us - 1) < 0.01
    assert r_bg.calibration["frames"] == r_sync.calibration["frames"] == 3


def test_a_due_frame_that_finds_the_worker_busy_is_skipped_not_queued():
    from receiver.equalizers.calibration import BackgroundCalibration, ExposureCalibrator
    from receiver.types import RoiSignal

    import numpy as np
    import threading

    link = LinkParams(exposure_us=444.0)
    cal = ExposureCalibrator(link, every=1)
    gate = threading.Event()
    real = cal.measure
    cal.measure = lambda roi: (gate.wait(5), real(roi))[1]  # a measurement that lasts until released
    bg = BackgroundCalibration(cal)
    roi = RoiSignal(pixels=np.random.default_rng(0).random((300, 8)).astype(np.float32), row0=0, link=link)
    for _ in range(4):
        bg.update(roi)  # every frame is due; the worker holds the first
    assert bg.skipped == 3
    gate.set()
    assert bg.wait() and bg.measured == 1  # one measurement ran; the three due frames behind it were dropped


@pytest.mark.parametrize("overrides, background", [({"replay": "cap"}, False), ({"replay": "cap", "pace": True}, True),
                                                   ({}, True)])
def test_the_daemon_calibrates_in_the_background_only_for_live_sources(overrides, background):
    settings, _ = load_settings(overrides, None, env={})
    dec = default_decoder_factory(SimConfig().scene(), settings)
    assert dec.calibrate_in_background is background


def test_the_first_scan_does_not_settle_on_a_manchester_null(tmp_path):
    """Declared 628 µs, true 785 µs (+25 %, the end of the first frame's +-25 % scan), ESR 8.3, on the
    camera model of benchmarks/other_camera.py (not occ-sim), IMX477, 20 dB, 20 frames (about 540 data
    bits).  The scan's path metric preferred 565 µs, a 3-bit null, whose fit needs an LED "off" level of
    -1.5x the signal's mean; calibrated there the default path lost every packet.  The scan now keeps only
    physical hypotheses."""
    from other_camera_support import decode_other_camera

    settings, _ = load_settings({"replay": str(tmp_path)}, None, env={})
    s, _, res = decode_other_camera(tmp_path, "imx477-2028x1080", 785.0, seed=119, frames=20,
                                    decoder=lambda scene: default_decoder_factory(scene, settings),
                                    declared_off=-0.2)
    assert s.bits >= 500
    assert abs(res.exposure_us / 785.0 - 1) < 0.01, res.calibration
    assert s.ber <= 1e-3 and s.false_packets == 0, f"{s.describe()}, missed {s.missed}"


def test_at_a_manchester_null_the_declared_chip_time_is_kept():
    """At whole bits (here 40 rows = 756.14 µs = 4 bits on the IMX219 row period) the fitted chip period
    comes out 0.1-0.4 % long: 1-4 rows of drift over a frame, which costs packets at the frame's foot.
    The calibrated exposure is still used, the chip time stays the declared one; off the null both are."""
    from receiver.pipeline import FrameDecoder

    def links_used(exposure_us, tx_ppm=0.0):
        cfg = SimConfig(link=LinkParams(exposure_us=exposure_us), framing=Framing(data_bits=18), snr_db=20.0,
                        source_rows=(0.05, 0.95), seed=3, tx_ppm=tx_ppm).keep_columns(32)
        dec = FrameDecoder(cfg.scene(), equalizer="mlse", calibrate_every=30)
        results = [dec.decode(f) for f, _ in simulate_frames(cfg, 4)]
        return results[-1], set(dec._decoders)

    res, links = links_used(756.14)
    assert res.calibration["frames"] >= 1 and abs(res.calibration["symbol_us"] / 94.5 - 1) > 2e-4  # the fit's own
    assert {lk.symbol_us for lk in links} == {94.5}
    res, links = links_used(470.0, tx_ppm=-2000.0)  # ESR 5: off the null, a slow transmitter is followed
    assert any(abs(lk.symbol_us / (94.5 * 1.002) - 1) < 5e-4 for lk in links), [lk.symbol_us for lk in links]


@pytest.mark.parametrize("tx_ppm", [10_000.0, -10_000.0])
def test_at_a_manchester_null_a_transmitter_clock_1_percent_off_is_followed(tx_ppm):
    """A reading further from the declared chip time than the null's own bias (FrameDecoder.NULL_SYMBOL_BIAS)
    is a transmitter clock's error, e.g. an RC oscillator's 1 %: the calibration's chip time goes to the trial
    and decodes.  At 567.1 µs (30 rows, 3 whole bits, ESR 6.0) with the declared 94.5 µs kept, a chip 1 % short
    drifts 2 chips over the frame's 1,000 rows, and the packets went missing from the frame's middle on (on the
    other camera model: 15 of 44 packets lost at IMX219 718 µs).  occ-sim, auto, 8 frames of 32 columns, 20 dB,
    18-bit packets: about 330 data bits."""
    from receiver.pipeline import FrameDecoder

    cfg = SimConfig(link=LinkParams(exposure_us=567.1), framing=Framing(data_bits=18), snr_db=20.0,
                    source_rows=(0.05, 0.95), seed=3, tx_ppm=tx_ppm).keep_columns(32)
    dec = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    truth, got = [], []
    for frame, tr in simulate_frames(cfg, 8):
        got += [p.to_dict() for p in dec.decode(frame).packets]
        truth += tr
    true_chip = 94.5 / (1 + tx_ppm * 1e-6)
    used = {lk.symbol_us for lk in dec._decoders}
    assert any(abs(sym / true_chip - 1) < 3e-3 for sym in used), used  # within the null's bias of the true chip
    s = score_packets([t for t in truth if t["frame"] >= 4], [p for p in got if p["frame"] >= 4])  # the trial over
    assert s.bits >= 150 and s.missed == 0 and s.errors == 0 and s.false_packets == 0, s.describe()
