"""A source with soft edges (a diffuser's rim, a defocused lamp): its roll-off rows are not lit rows.

The fall-off fit is a smooth polynomial; it cannot follow a roll-off a few rows wide, so those rows
reach the equalizers scaled wrongly.  ``mlse`` then decided the last bits of packets ending near the
source's lower edge wrongly and published them (benchmarks/other_camera.py, a camera model that is
not occ-sim: IMX219, 718 µs, 20 dB).  ``trim_soft_edges`` leaves the roll-off out of the lit rows.
"""

from __future__ import annotations

import numpy as np
import pytest
from other_camera_support import decode_other_camera

from benchmarks.other_camera import OtherCamera
from receiver.frontend.preprocess import SOFT_EDGE_KEEP, falloff_profile, trim_soft_edges
from receiver.io.capture import open_capture
from receiver.phy.framing import Framing
from receiver.phy.sensors import SENSORS

N = 400
ROWS_PER_CHIP = 5.0


def _plateau(soft_rows: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Light over N rows lit from 20 to 380 (a gentle fall-off), with logistic edges ``soft_rows`` wide
    (None: hard edges), and the smooth profile a fit would give (the fall-off without the edges)."""
    r = np.arange(N, dtype=float)
    profile = 1.0 - 0.3 * ((r - 200) / 200) ** 2
    if soft_rows is None:
        edge = ((r >= 20) & (r < 380)).astype(float)
    else:
        s = soft_rows / 4.4
        edge = 1 / (1 + np.exp(-(r - 20) / s)) / (1 + np.exp((r - 380) / s))
    return profile * edge, profile


def test_the_roll_off_of_a_soft_edge_is_left_out():
    light, profile = _plateau(6.0)
    lit = (14, 386)  # what find_lit_rows takes: every row above 30 % of the interior
    a, b = trim_soft_edges(light, profile, lit, 0, ROWS_PER_CHIP, esr=7.6)
    q = light / profile
    assert q[a] >= SOFT_EDGE_KEEP and q[a - 1] < SOFT_EDGE_KEEP
    assert q[b - 1] >= SOFT_EDGE_KEEP and q[b] < SOFT_EDGE_KEEP
    assert 14 < a < 26 and 374 < b < 386


def test_frame_rows_are_kept_apart_from_roi_rows():
    light, profile = _plateau(6.0)
    a0, b0 = trim_soft_edges(light, profile, (14, 386), 0, ROWS_PER_CHIP, esr=7.6)
    # the same ROI starting at frame row 100: the same rows, 100 further down
    assert trim_soft_edges(light, profile, (114, 486), 100, ROWS_PER_CHIP, esr=7.6) == (a0 + 100, b0 + 100)


def test_a_hard_edge_loses_no_row():
    light, profile = _plateau(None)
    assert trim_soft_edges(light, profile, (20, 380), 0, ROWS_PER_CHIP, esr=7.6) == (20, 380)


def test_no_more_than_two_chips_come_off_an_edge():
    light, profile = _plateau(60.0)  # a very soft edge: the roll-off is 12 chips wide
    a, b = trim_soft_edges(light, profile, (14, 386), 0, ROWS_PER_CHIP, esr=7.6)
    assert (a, b) == (14 + 10, 386 - 10)


def test_the_fall_off_fitted_to_the_trimmed_rows_follows_the_source():
    """Fitted over the whole ROI, the 8-chip mean near its ends mixes in the dark rows and the roll-off,
    and bends the fit; fitted to the trimmed lit rows it stays within 1 % of the true fall-off there."""
    light, profile = _plateau(6.0)
    roi = np.concatenate([np.zeros(10), light, np.zeros(10)])  # the ROI: two chips of dark rows either side
    true = np.concatenate([profile[:1].repeat(10), profile, profile[-1:].repeat(10)])
    lit = trim_soft_edges(roi, falloff_profile(roi, ROWS_PER_CHIP, 4), (24, 396), 0, ROWS_PER_CHIP, 7.6)
    rows = slice(*lit)
    whole = falloff_profile(roi, ROWS_PER_CHIP, 4)
    trimmed = falloff_profile(roi, ROWS_PER_CHIP, 4, lit=lit)
    assert np.abs(trimmed[rows] / true[rows] - 1).max() < 0.01
    assert np.abs(whole[rows] / true[rows] - 1).max() > 0.02


@pytest.mark.parametrize("esr", [0.9, 1.5, 1.99])
def test_exposures_shorter_than_a_bit_are_left_alone(esr):
    """A row then integrates part of a bit: its level, even averaged over frames, follows the data."""
    light, profile = _plateau(6.0)
    assert trim_soft_edges(light, profile, (14, 386), 0, ROWS_PER_CHIP, esr=esr) == (14, 386)


def _decode_other_camera(tmp_path, exposure_us: float, seed: int):
    """A 60-frame capture of benchmarks/other_camera.py at the IMX219's timing, 20 dB, 18-bit packets,
    decoded by the default path (auto, self-calibration every 30 frames) and scored; and the camera."""
    score, cam, _ = decode_other_camera(tmp_path, "imx219-1080p", exposure_us, seed, frames=60)
    return score, cam


def test_a_soft_edged_source_on_another_camera_model_publishes_no_wrong_packet(tmp_path):
    """60 frames (2,376 data bits) from benchmarks/other_camera.py at IMX219, 718 µs (ESR 7.6), 20 dB:
    before the trim, one packet ending 20 rows above the lower edge was lost (BER 3.8e-3)."""
    score, _ = _decode_other_camera(tmp_path, 710.0, seed=9)
    assert score.bits >= 2300
    assert score.false_packets == 0 and score.packet_errors == 0
    assert score.ber <= 1e-3, score.describe()


def test_a_soft_edged_source_at_the_four_bit_null_loses_no_packet(tmp_path):
    """IMX219, 760 µs requested, 756.1 µs (40 rows, 4 whole bits: ESR 8.0, where rows see only differences
    of bits 4 apart), 20 dB, 60 frames (2,430 data bits), the same camera model.  There the calibration's
    chip period came out 0.09 % long; decoding with it drifted a row over the frame and lost a packet at its
    foot.  At a Manchester null the declared chip time is now kept (receiver.pipeline)."""
    score, cam = _decode_other_camera(tmp_path, 760.0, seed=18)
    assert round(cam.exp / SENSORS["imx219-1080p"].row_period_us) == 40
    assert score.bits >= 2400
    assert score.false_packets == 0 and score.packet_errors == 0
    assert score.ber <= 1e-3, f"{score.describe()}, missed {score.missed}"


def test_the_roll_off_is_left_out_from_the_first_frame_on(tmp_path):
    """The first calibration reads the first frames, so the roll-off must be out of the lit rows before
    the level has been averaged over 4 frames: told from the first frame's level against a fall-off
    fitted to the lit rows alone.  Frame 0 of the other camera model (soft edges about 6 rows wide)."""
    from receiver.frontend.preprocess import Preprocessor

    mode = SENSORS["imx219-1080p"]
    cam = OtherCamera(mode.row_period_us, 610.0, mode.exposure_step_us, 20.0, Framing(data_bits=18), seed=3)
    cam.write(tmp_path, 1, "imx219-1080p")
    cap = open_capture(tmp_path)
    res = Preprocessor(cap.scene).process(next(iter(cap)))
    assert res.roi is not None and res.lit is not None
    pad = int(np.ceil(2 * cap.scene.link.rows_per_chip))
    found = (res.lit[0] + pad, res.lit[1] - pad)  # the lit rows as found, before the trim
    lit = (res.roi.row0 + res.roi.lit[0], res.roi.row0 + res.roi.lit[1])
    assert found[0] < lit[0] <= found[0] + 2 * pad and found[1] - 2 * pad <= lit[1] < found[1], (found, lit)


def test_a_soft_edged_source_at_the_four_bit_null_loses_no_packet_in_its_first_frames(tmp_path):
    """IMX219, 756.1 µs (ESR 8.0), 20 dB, 60 frames (2,394 data bits), another seed of the same camera model.
    With the roll-off trimmed only once the level was averaged over 4 frames, and told from the whole
    ROI's fall-off fit, a packet of frame 5 was lost and a false one published at the source's edge."""
    score, cam = _decode_other_camera(tmp_path, 760.0, seed=10018)
    assert round(cam.exp / SENSORS["imx219-1080p"].row_period_us) == 40
    assert score.bits >= 2350
    assert score.false_packets == 0 and score.packet_errors == 0
    assert score.missed == 0 and score.ber <= 1e-3, f"{score.describe()}, missed {score.missed}"
