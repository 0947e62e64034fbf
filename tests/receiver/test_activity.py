"""A source that is not sending is not decoded (receiver/frontend/activity.py).

With 18-bit packets a packet checks only 12 known line bits, and a steadily lit source's noise passed
them about once a second (benchmarks/other_camera.py ``--extinction 1``: 49 false packets in 1,560
frames).  Bit counts: every test below that scores packets says how many data bits it scored.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import pytest

from receiver.frontend.activity import ActivityCheck, ActivityConfig
from receiver.frontend.preprocess import PreprocessConfig
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.scoring import score_packets
from receiver.tools.simulate import SimConfig, Simulator
from receiver.types import Frame

from tests.receiver.other_camera_support import decode_other_camera

SHORT = Framing(data_bits=18)


def _scene(exposure_us: float, snr_db: float, transmit: str = "data", seed: int = 3, **kw) -> SimConfig:
    return SimConfig(link=LinkParams(exposure_us=exposure_us), framing=SHORT, snr_db=snr_db, transmit=transmit,
                     source_rows=(0.05, 0.95), seed=seed, **kw).keep_columns(48)


def _decode(cfg: SimConfig, frames: int, dec: FrameDecoder | None = None, first: int = 0):
    sim = Simulator(cfg)
    dec = dec or FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    results, truth = [], []
    for k in range(first, first + frames):
        results.append(dec.decode(sim.render(k)))
        truth += sim.truth_packets(k)
    return dec, results, truth


@pytest.mark.parametrize("exposure_us", [310.0, 444.0, 800.0])
def test_a_steady_source_publishes_nothing(exposure_us, caplog):
    """occ-sim's steadily lit source, 120 frames at 20 dB, the default path, frame by frame: no packet after
    the first frame (which has no frame before it to be compared with: the daemon holds a stream's first
    frames, and judges them together, test_a_steady_capture_replays_to_nothing), and the log says why.
    At 800 us (ESR 8.5, where only mlse holds) the column binning starts after the first frame, and the
    binned ROI's first frame has none to be compared with either.
    (Without the check, these frames published 4, 5 and 3 false packets after the first.)"""
    caplog.set_level(logging.INFO, logger="occ-rx.pipeline")
    dec, results, truth = _decode(_scene(exposure_us, 20.0, transmit="on"), 120)
    assert truth == []
    assert sum(len(r.packets) for r in results[1:]) == 0
    first = 2 if dec.preprocessor.binning.factor > 1 else 1
    assert all(r.idle for r in results[first:])
    assert dec.preprocessor.activity.pooled < ActivityConfig().threshold
    assert any("shows no modulation over its noise" in r.message for r in caplog.records)


def test_the_other_camera_steady_source_publishes_nothing(tmp_path):
    """The other camera model's steady source (its "off" as bright as "on", demosaiced, textured), 60 frames."""
    s, _, last = decode_other_camera(tmp_path, "imx219-1080p", 470.0, 61, 60, from_frame=1, extinction=1.0)
    assert s.decoded == 0 and s.false_packets == 0
    assert last.idle


def test_a_steady_capture_replays_to_nothing(tmp_path):
    """``occ-rx --replay`` of a steady source (the daemon holds the first 16 frames and primes the check with
    them): not a single packet, the first frame's included, where it published 3 before."""
    import subprocess
    import sys

    from receiver.tools.simulate import write_capture

    cfg = _scene(444.0, 20.0, transmit="on", seed=3)
    write_capture(cfg, 60, tmp_path / "cap")
    p = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(tmp_path / "cap"),
                        "--log-level", "info"], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert [ln for ln in p.stdout.splitlines() if '"packet"' in ln or '"data_bits"' in ln] == []
    assert "frames are not decoded until it does" in p.stderr
    assert "frames: 60 decoded of 60 read (60 with the source not sending)" in p.stderr
    off = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(tmp_path / "cap"),
                          "--log-level", "info", "--min-activity", "0"], capture_output=True, text=True, timeout=300)
    assert off.returncode == 0, off.stderr[-2000:]
    assert "frames are not decoded" not in off.stderr  # --min-activity 0: every frame decoded, as before


def test_a_modulated_source_at_low_snr_is_decoded_in_every_frame():
    """ESR 7.4 at 8 dB (mlse's FEC crossing at ESR 6.7 lies at 8.2 dB): the check never stops a frame,
    and the packets are those decoded without it (1,818 data bits)."""
    cfg = _scene(700.0, 8.0)
    dec, results, truth = _decode(cfg, 45)
    assert not any(r.idle for r in results)
    assert dec.preprocessor.activity.pooled >= ActivityConfig().threshold
    off = FrameDecoder(cfg.scene(), equalizer="auto", calibrate_every=30)
    off.preprocessor.activity.config = replace(ActivityConfig(), enabled=False)
    _, plain, _ = _decode(cfg, 45, off)
    s = score_packets(truth, [p.to_dict() for r in results for p in r.packets])
    assert s.bits >= 1_700
    assert [p.to_dict() for r in results for p in r.packets] == [p.to_dict() for r in plain for p in r.packets]


def test_a_transmitter_that_starts_is_decoded_from_its_first_frame():
    """60 frames of a steady source, then the same scene sending: its first frame's packets are published."""
    steady, sending = _scene(444.0, 20.0, transmit="on"), _scene(444.0, 20.0)
    dec, results, _ = _decode(steady, 60)
    assert results[-1].idle
    _, results, truth = _decode(sending, 5, dec, first=60)
    first = [t for t in truth if t["frame"] == 60]
    assert first and not results[0].idle
    s = score_packets(first, [p.to_dict() for p in results[0].packets])
    assert s.decoded == len(first) and s.errors == 0


def test_a_source_saturated_flat_is_not_decoded():
    """Every pixel of the source's rows clipped (all 1.0 after linearisation): the frames cannot differ, and
    the check stops decoding (a repeated frame, whose rows vary, gives no verdict instead)."""
    chk = ActivityCheck()
    flat = np.ones((900, 16), np.float32)
    assert chk.update(flat, 100, (0, 900), None, 5.0, key=(0, 16))  # the first frame: nothing to compare
    assert not chk.update(flat.copy(), 100, (0, 900), None, 5.0, key=(0, 16))
    assert chk.last == 0.0 and not chk.open


def _pixels(rng, rows=900, cols=16, data=None):
    x = 0.5 + 0.02 * rng.standard_normal((rows, cols))
    if data is not None:
        x += data[:, None]
    return x.astype(np.float32)


def test_the_ratio_reads_one_on_noise_and_grows_with_data():
    rng = np.random.default_rng(0)
    noise = ActivityCheck()
    for _ in range(8):
        noise.update(_pixels(rng), 100, (0, 900), None, 5.0, key=(0, 16))
    assert 0.8 < noise.pooled < 1.2 and not noise.open
    data = ActivityCheck()
    chips = np.repeat(rng.integers(0, 2, 200), 5)[:900] * 0.01  # a weak swing: half the noise's std
    for k in range(8):
        data.update(_pixels(rng, data=np.roll(chips, 37 * k)), 100, (0, 900), None, 5.0, key=(0, 16))
    assert data.pooled > 1.5 and data.open


def test_a_repeated_frame_or_new_columns_do_not_close_it():
    rng = np.random.default_rng(1)
    chk = ActivityCheck()
    x = _pixels(rng)
    for _ in range(6):  # the same frame over and over (a harness that runs stages twice): no verdict
        assert chk.update(x, 100, (0, 900), None, 5.0, key=(0, 16))
    assert chk.pooled is None
    for _ in range(5):
        chk.update(_pixels(rng), 100, (0, 900), None, 5.0, key=(0, 16))
    assert not chk.open
    # other columns (or the binning's): nothing to compare with, the verdict stands until new ratios come
    assert not chk.update(_pixels(rng), 100, (0, 900), None, 5.0, key=(40, 16))
    assert chk.noise_var is None and not chk.open
    chk.update(_pixels(rng), 100, (0, 900), None, 5.0, key=(40, 16))
    assert chk.noise_var is not None


def test_rows_a_frame_could_not_use_are_left_out():
    """Rows the preprocessor marked unusable (NaN or inf in the frame) hold a stand-in value: left out of the
    ratio, also where the high-pass reads them.  Here they hold a level common to the columns that changes
    from frame to frame, which would read as data."""
    rng = np.random.default_rng(2)
    valid = np.ones(900, bool)
    valid[400:420] = False
    masked, unmasked = ActivityCheck(), ActivityCheck()
    for _ in range(8):
        x = _pixels(rng)
        x[400:420] = 1.0 + rng.random((20, 1)).astype(np.float32)
        masked.update(x, 100, (0, 900), valid, 5.0, key=(0, 16))
        unmasked.update(x, 100, (0, 900), None, 5.0, key=(0, 16))
    assert 0.8 < masked.pooled < 1.2 and not masked.open
    assert unmasked.pooled > 2.0


def test_once_decoding_a_dip_under_the_threshold_does_not_drop_frames():
    # the verdict has hysteresis: it opens from a pooled ratio of 1.3 and, once open, stays open down to 1.2. A
    # modulated source at 6 dB and ESR 6.2 on a 16-column ROI read 1.26-1.66 pooled and lost its packets in
    # the frames where the pool dipped under 1.3; a steady source reads 0.96-1.09 and never opens
    chk = ActivityCheck(ActivityConfig(memory=1))
    verdicts = []
    for ratio in (1.25, 1.35, 1.25, 1.21, 1.19, 1.25, 1.31):
        chk.admit(ratio, 1.0)
        verdicts.append(chk.open)
    assert verdicts == [False, True, True, True, False, False, True]
    steady = ActivityCheck(ActivityConfig(memory=8))
    for ratio in (1.09, 0.96, 1.05, 1.08, 1.0, 1.09, 1.02, 1.07, 1.09):
        steady.admit(ratio, 1.0)
        assert not steady.open
    assert ActivityCheck(ActivityConfig(threshold=1.1)).config.keep == 1.2  # a lower threshold bounds keep
    low = ActivityCheck(ActivityConfig(threshold=1.1, memory=1))
    low.admit(1.15, 1.0)
    low.admit(1.12, 1.0)
    assert low.open  # keep never lies above the threshold: min(keep, threshold)
    low.admit(1.05, 1.0)
    assert not low.open


def test_a_table_cell_at_low_snr_next_to_a_null_keeps_every_frame():
    # the validation table's cell that showed it (IMX477 1332x990, 585 us = ESR 6.2, 6 dB, 16 ROI columns):
    # with the threshold alone 6 frames of 180 were left out and 2 packets lost (18 errors in 1,656 data bits)
    from receiver.phy.sensors import SENSORS
    from receiver.tools import grid

    pt = grid.Point(585.0, SENSORS["imx477-1332x990"].row_period_us, "imx477-1332x990")
    cell = grid.measure(grid.FrameStore(pt, 1600), 6.0, "mlse")
    assert cell["bits"] >= 1600
    assert cell["errors"] == 0 and cell["missed"] == 0 and cell["false_packets"] == 0, cell


def test_a_source_narrower_than_the_groups_is_not_judged_and_not_decoded():
    """Sending, on the 4 middle columns of 16 (the gap between the two groups): both groups saw the background,
    their difference carried what their sum does, and the ratio read about 1 ("no modulation").  Too few lit
    columns for two groups GAP apart: the check says it cannot tell (``narrow``: the lit columns), pools
    nothing, and frames are not decoded (decoded anyway such a source passed false packets when steady);
    a steady source on every column is measured as before."""
    rng = np.random.default_rng(5)
    chips = np.repeat(rng.integers(0, 2, 200), 5)[:900].astype(np.float32)
    narrow, wide = ActivityCheck(), ActivityCheck()
    for k in range(8):
        x = 0.02 * rng.standard_normal((900, 16)).astype(np.float32)  # the background, levelled to 0
        x[:, 6:10] += 0.5 + 0.2 * np.roll(chips, 37 * k)[:, None]
        assert not narrow.update(x, 100, (0, 900), None, 5.0, key=(0, 16))
        assert narrow.narrow == 4
        full = 0.02 * rng.standard_normal((900, 16)).astype(np.float32) + 0.5
        wide.update(full, 100, (0, 900), None, 5.0, key=(0, 16))  # steady, on every column
        assert wide.narrow is None
    assert narrow.pooled is None  # nothing measured: nothing pooled
    assert not wide.open
    assert ActivityCheck(ActivityConfig(enabled=False)).update(x, 100, (0, 900), None, 5.0, key=(0, 16))


@pytest.mark.parametrize("sending", [True, False])
def test_a_source_on_7_of_16_columns_is_measured_on_its_own_columns(sending):
    """7 lit columns (3 to 9): the usual groups (columns 0-5 and 10-15) lie mostly off it, so the groups move to
    its ends (columns 3 and 8, one column each, GAP apart): a steady one closes, a sending one opens."""
    rng = np.random.default_rng(8)
    chips = np.repeat(rng.integers(0, 2, 200), 5)[:900].astype(np.float32)
    chk = ActivityCheck()
    for k in range(8):
        x = 0.02 * rng.standard_normal((900, 16)).astype(np.float32)
        x[:, 3:10] += 0.5 + (0.05 * np.roll(chips, 37 * k)[:, None] if sending else 0.0)
        chk.update(x, 100, (0, 900), None, 5.0, key=(0, 16))
        assert chk.narrow is None
    assert chk.open == sending
    assert (chk.pooled > 1.5) if sending else (0.7 < chk.pooled < 1.3)


def test_the_other_camera_4_columns_wide_source_says_why_it_is_not_decoded(tmp_path, caplog):
    """The other camera model with its diffuser 4 columns wide (a small or far source), IMX219 at 310 us,
    20 frames of 18-bit packets (792 data bits): the log says that whether it sends cannot be measured and
    how to decode it anyway, not that it shows no modulation; with the check off (``--min-activity 0``)
    every packet decodes, with no false one."""
    caplog.set_level(logging.INFO, logger="occ-rx.pipeline")
    s, _, last = decode_other_camera(tmp_path / "a", "imx219-1080p", 310.0, 81, 20, source_cols=4.0)
    assert s.bits == 792 and s.decoded == 0 and s.false_packets == 0 and last.idle
    text = [r.message for r in caplog.records]
    assert any("cannot be measured against its noise" in t and "--min-activity 0" in t for t in text)
    assert not any("shows no modulation" in t for t in text)

    def unchecked(scene):
        pre = PreprocessConfig(activity=ActivityConfig(enabled=False))
        return FrameDecoder(scene, equalizer="auto", calibrate_every=30, preprocess_config=pre)

    s, _, _ = decode_other_camera(tmp_path / "b", "imx219-1080p", 310.0, 81, 20, decoder=unchecked, source_cols=4.0)
    assert s.packets == 44 and s.bits == 792
    assert s.missed == 0 and s.errors == 0 and s.false_packets == 0
