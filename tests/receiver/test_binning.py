"""More of a wide source's columns in each ROI column while the SNR is low (receiver/frontend/binning.py).

Bit counts: each test that scores packets says how many data bits it scored.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from receiver.frontend.binning import BinningConfig, ColumnBinning, source_extent
from receiver.frontend.preprocess import PreprocessConfig
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.scoring import score_packets
from receiver.tools.simulate import SimConfig, Simulator

from tests.receiver.other_camera_support import decode_other_camera

SHORT = Framing(data_bits=18)


def _scene(exposure_us: float, snr_db: float, columns: int = 160, seed: int = 4, **kw) -> SimConfig:
    return SimConfig(link=LinkParams(exposure_us=exposure_us), framing=SHORT, snr_db=snr_db,
                     source_rows=(0.05, 0.95), seed=seed, **kw).keep_columns(columns)


def _run(cfg: SimConfig, frames: int, binning: bool = True):
    pre = PreprocessConfig(binning=BinningConfig(enabled=binning))
    dec = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30, preprocess_config=pre)
    sim = Simulator(cfg)
    truth, got, factors = [], [], []
    for k in range(frames):
        truth += sim.truth_packets(k)
        got += [p.to_dict() for p in dec.decode(sim.render(k)).packets]
        factors.append(dec.preprocessor.binning.factor)
    return score_packets(truth, got), factors, dec


def test_a_noisy_wide_source_is_binned_and_decodes(caplog):
    """occ-sim at ESR 6.9 (650 us), 7 dB, its 160-column source: from the second frame on each ROI column
    averages 7 of them (its fall-off across the columns leaves 124 with 70 % of the centre's light), and the
    packets decode (1,800 data bits or more)."""
    caplog.set_level(logging.INFO, logger="occ-rx.pipeline")
    cfg = _scene(650.0, 7.0)
    s, factors, _ = _run(cfg, 50)
    plain, flat, _ = _run(cfg, 50, binning=False)
    assert s.bits >= 1_800 and plain.bits == s.bits
    assert factors[1:] == [7] * 49 and set(flat) == {1}
    assert s.ber <= 1e-3 and s.false_packets == 0
    assert plain.ber > 3.8e-3  # the same frames, 16 columns: above the FEC limit
    assert any("each ROI column now averages 7" in r.message for r in caplog.records)


def test_a_clean_source_keeps_its_own_16_columns():
    """At 20 dB and above nothing changes: the validation table's scenes, and the fast path's cost."""
    for snr in (20.0, 30.0):
        _, factors, _ = _run(_scene(444.0, snr), 40)
        assert set(factors) == {1}


def test_a_narrow_source_is_not_binned():
    """A source 24 columns wide has no second ROI's worth of columns: nothing to average."""
    _, factors, _ = _run(_scene(444.0, 7.0, columns=48, source_width=24), 40)
    assert set(factors) == {1}


def test_the_binning_stops_when_the_noise_goes():
    cfg = _scene(444.0, 6.0)
    dec = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    noisy, clean = Simulator(cfg), Simulator(replace(cfg, snr_db=35.0))
    for k in range(10):
        dec.decode(noisy.render(k))
    assert dec.preprocessor.binning.factor == 7
    for k in range(10, 75):
        dec.decode(clean.render(k))
    assert dec.preprocessor.binning.factor == 1


def test_the_other_camera_at_12_db(tmp_path):
    """The other camera model (demosaiced: neighbouring columns share noise) at 12 dB, IMX219 760 us (ESR 8.0,
    next to the 4-bit null), 40 frames: with 16 columns it lost 10 of 89 packets; binned, none (1,602 bits)."""
    s, _, _ = decode_other_camera(tmp_path / "binned", "imx219-1080p", 760.0, 32, 40, snr_db=12.0)
    plain, _, _ = decode_other_camera(
        tmp_path / "plain", "imx219-1080p", 760.0, 32, 40, snr_db=12.0,
        decoder=lambda scene: FrameDecoder(scene, equalizer="auto", calibrate_every=30,
                                           preprocess_config=PreprocessConfig(binning=BinningConfig(enabled=False))))
    assert s.bits == plain.bits >= 1_600
    assert plain.missed >= 5
    assert s.missed == 0 and s.errors == 0 and s.false_packets == 0


def test_source_extent():
    levels = np.array([0.1, 0.1, 0.5, 0.8, 0.9, 1.0, 0.95, 0.9, 0.6, 0.1])
    assert source_extent(levels, 5, 0.1, 0.7) == (3, 8)  # 0.8-0.9 hold 78-89 % of the centre's 0.9 above 0.1
    assert source_extent(levels, 0, 0.1, 0.7) == (0, 1)  # no light above the background: the column alone


def test_the_band_follows_the_roi():
    b = ColumnBinning()
    b.factor, b.first = 4, 100
    plane = np.full((64, 400), 128, np.uint8)
    lin = lambda x: x.astype(np.float32) / 255  # noqa: E731
    assert b.pixels(plane, 120, 16, lin).shape == (64, 16) and b.factor == 4
    b.pixels(plane, 300, 16, lin)  # the ROI moved out of the band: unbinned, and decided again at once
    assert b.factor == 1 and b.due()


def test_a_band_on_the_source_is_kept():
    """Once binning, a decision that finds the source where it was keeps the band (a new band restarts the
    averages over frames: light profile, ambient pattern); a band off the source is replaced."""
    b = ColumnBinning()
    plane = np.zeros((200, 400), np.uint8)
    plane[20:180, 100:260] = 200  # a source 160 columns wide
    lin = lambda x: x.astype(np.float32) / 255  # noqa: E731
    assert b.decide(5.0, plane, 170, 16, (20, 180), lin, 0.0) and b.factor == 8 and b.first == 114
    b.first = 110  # as if found a little to the left before
    assert not b.decide(5.0, plane, 170, 16, (20, 180), lin, 0.0) and (b.factor, b.first) == (8, 110)
    b.first = 60  # off the source
    assert b.decide(5.0, plane, 170, 16, (20, 180), lin, 0.0) and b.first == 114
    assert b.decide(40.0, plane, 170, 16, (20, 180), lin, 0.0) and b.factor == 1  # clean: its own columns


def test_a_scene_only_mlse_holds_at_is_binned_at_20_db(caplog):
    """At 20 dB the binning also acts where, on the source's own columns, only mlse would hold (its cost
    dwarfs the binning's): occ-sim at ESR 8.5 (800 us, past every CAE). auto keeps mlse, chosen as on the
    source's own columns, and the log says why."""
    caplog.set_level(logging.INFO, logger="occ-rx.pipeline")
    s, factors, dec = _run(_scene(800.0, 20.0), 30)
    assert factors[1:] == [7] * 29
    assert dec.preprocessor.binning.for_cost
    assert any("a scene only mlse holds at" in r.message for r in caplog.records)
    assert s.bits >= 1_000 and s.errors == 0 and s.false_packets == 0
    assert dec._auto.current == "mlse" and dec._auto.snr < 21.0  # the own columns' SNR, not the binned ROI's


def test_the_other_camera_under_texture_and_flicker(tmp_path):
    """The other camera model's hardest 20 dB scene: a 15 % texture under full 100 Hz flicker, IMX219 760 us
    (ESR 8.0), mlse, frame by frame without the daemon's start-up hold, scored from frame 10 on (1,224 data
    bits): on the source's own 16 columns 120 errors (13 packets of 68 lost); binned for mlse's sake, one
    packet.  (Replayed with the start-up hold, all 90 of the capture's packets decode.)"""
    kw = dict(snr_db=20.0, texture=0.15, flicker=1.0, from_frame=10)
    s, _, _ = decode_other_camera(tmp_path / "binned", "imx219-1080p", 760.0, 62, 40, **kw)
    plain, _, _ = decode_other_camera(
        tmp_path / "plain", "imx219-1080p", 760.0, 62, 40,
        decoder=lambda scene: FrameDecoder(scene, equalizer="auto", calibrate_every=30,
                                           preprocess_config=PreprocessConfig(binning=BinningConfig(enabled=False))),
        **kw)
    assert s.bits == plain.bits >= 1_200
    assert plain.missed >= 8
    assert s.missed <= 1 and s.false_packets == 0


def test_the_start_up_hold_bins_from_the_first_frame():
    """The daemon's start-up hold (FrameDecoder.prime): where the binning starts in the held frames, they are
    measured again binned from the first, and the stream's first frame is binned too (without the hold the
    first frame decides, for the frames after it)."""
    cfg = _scene(800.0, 20.0)
    sim = Simulator(cfg)
    frames = [sim.render(k) for k in range(8)]
    dec = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    dec.prime(frames)
    assert dec.preprocessor.process(frames[0]).binned == 7
    unprimed = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    assert unprimed.preprocessor.process(frames[0]).binned == 1
    assert unprimed.preprocessor.process(frames[1]).binned == 7


def test_the_start_up_hold_bins_for_the_link_the_calibration_measures():
    """A declared exposure 20 % short (628 us for a true 785 us, ESR 6.65 for 8.31): at the declared ESR the
    table has a CAE holding, at the true one only mlse.  The start-up hold measures the first held frame's
    exposure, so the held frames, and the stream's first frame, are binned for the link they will be decoded
    with; and once the calibration's link is in use the binning keeps to it.  Without the calibration the
    declared link alone decides (unbinned).  (The other camera model lost a packet at the source's edge on
    frame 1 of such a capture while its first frames went unbinned: docs/auto.md, "Session 19".)"""
    cfg = _scene(785.0, 20.0, declared_exposure_us=628.0)
    sim = Simulator(cfg)
    frames = [sim.render(k) for k in range(8)]
    declared = cfg.scene().link
    assert declared.exposure_us == 628.0
    dec = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    table = dec._auto.table
    assert table.choose(declared, 20.0).name != "mlse"
    assert table.choose(replace(declared, exposure_us=785.0), 20.0).name == "mlse"
    dec.prime(frames)
    assert getattr(dec, "_prime_links", None) is None  # only while prime() runs
    assert dec.decode(frames[0]).packets is not None and dec.preprocessor.binning.factor == 7
    for f in frames[1:]:
        dec.decode(f)
    assert abs(dec._gate.in_use.exposure_us - 785.0) < 8.0  # the calibration's link won its trial
    assert dec.preprocessor.binning.factor == 7
    blind = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=0)
    blind.prime(frames)
    assert blind.preprocessor.process(frames[0]).binned == 1


def test_only_a_far_proposal_counts_for_the_binning():
    """A calibrated exposure on trial counts for the binning only when it is more than the gate's FAR (5 %)
    from the link in use: the trial adopts such a one unless its packets say otherwise, and keeps a nearer one
    only if they say so.  Binning for a near one that was then not adopted left a CAE decoding binned frames,
    and restarted the averages when the binning stopped: two packets with a wrong bit on the other camera
    under full flicker (IMX477 660 us, docs/auto.md "Session 19")."""
    from receiver.types import SceneInfo

    declared = LinkParams(row_period_us=15.167, exposure_us=667.0)
    dec = FrameDecoder(SceneInfo(link=declared), equalizer="auto", calibrate_every=30)
    near, far = replace(declared, exposure_us=655.0), replace(declared, exposure_us=785.0)
    assert dec._gate.links(declared, near) == (declared, near)  # on trial, 1.8 % off
    assert dec._decoding_links(declared) == (declared,)
    assert dec._gate.links(declared, far) == (declared, far)  # another trial, 18 % off
    assert dec._decoding_links(declared) == (declared, far)
    assert FrameDecoder(SceneInfo(link=declared), equalizer="auto")._decoding_links(declared) == (declared,)


def test_max_bin_on_the_command_line(tmp_path):
    """``occ-rx --max-bin 1`` keeps the ROI's own columns on a noisy wide source; the default bins it (the log
    says so)."""
    import subprocess
    import sys

    from receiver.tools.simulate import write_capture

    write_capture(_scene(650.0, 7.0), 12, tmp_path / "cap")
    args = [sys.executable, "-m", "receiver.service.cli", "--replay", str(tmp_path / "cap"), "--log-level", "info"]
    on = subprocess.run(args, capture_output=True, text=True, timeout=300)
    off = subprocess.run(args + ["--max-bin", "1"], capture_output=True, text=True, timeout=300)
    assert on.returncode == off.returncode == 0, on.stderr[-2000:] + off.stderr[-2000:]
    assert "each ROI column now averages 7" in on.stderr
    assert "each ROI column now averages" not in off.stderr
