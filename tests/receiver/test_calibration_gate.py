"""Self-calibration where it pays (``receiver.pipeline.CalibrationGate``): a measured exposure replaces the
declared one only once it has decoded more, and surer, packets from the same frames.

Near a Manchester null, or on a source a few hundred rows tall, the timing fit has little swing to fit
and can come out several per cent off with a high confidence; decoding with it then lost every packet
(benchmarks/other_camera.py, a camera model that is not occ-sim).  A declared exposure 20 % off must
still be measured away (tests/receiver/test_declared_exposure_off.py).
"""

from __future__ import annotations

import logging

import pytest

from receiver.phy.link import LinkParams
from receiver.pipeline import CalibrationGate

from other_camera_support import decode_other_camera

DECLARED = LinkParams(exposure_us=444.0)


def _link(exposure_us: float, symbol_us: float | None = None) -> LinkParams:
    return LinkParams(DECLARED.row_period_us, exposure_us, symbol_us or DECLARED.symbol_us)


def _gate() -> CalibrationGate:
    g = CalibrationGate()
    assert g.links(DECLARED, DECLARED) == (DECLARED, None)  # the declared link needs no trial
    return g


def test_a_measurement_that_decodes_more_is_adopted_and_then_refined_without_a_trial():
    g, m = _gate(), _link(500.0)
    assert g.links(DECLARED, m) == (DECLARED, m)  # on trial: the frame is decoded with both
    assert g.record(1.0, 2.0) is None  # one packet's worth ahead: not yet LEAD
    verdict = g.record(0.5, 1.0)
    assert verdict and "decoding with exposure 500 us" in verdict and g.in_use == m
    # the next measurement, within 1 % of the link that won: taken as it is
    m2 = _link(503.0)
    assert g.links(DECLARED, m2) == (m2, None) and g.in_use == m2


def test_a_measurement_that_decodes_fewer_is_not_used_nor_tried_again_while_it_stays():
    g, m = _gate(), _link(350.0)
    assert g.links(DECLARED, m) == (DECLARED, m)
    assert g.record(2.0, 0.0) and g.in_use == DECLARED and g.rejected == m  # two packets behind: rejected
    assert g.links(DECLARED, _link(352.0)) == (DECLARED, None)  # within 1 % of the rejected one
    m3 = _link(400.0)
    assert g.links(DECLARED, m3) == (DECLARED, m3)  # moved away from it: a new trial


def test_a_margin_is_needed_to_leave_the_link_in_use():
    g, m = _gate(), _link(430.0)
    g.links(DECLARED, m)
    assert g.record(2.0, 2.0) is None and g.record(2.0, 2.2) is None
    assert g.record(2.0, 2.1) is None  # 6.3 against 6.0 after 3 frames: within MARGIN, the trial goes on
    g2, m2 = _gate(), _link(430.0)
    g2.links(DECLARED, m2)
    for _ in range(2):
        g2.record(2.0, 2.0)
    assert g2.record(2.0, 2.7) and g2.in_use == m2  # 6.7 against 6.0: more than MARGIN


@pytest.mark.parametrize("measured_us, adopted", [(430.0, False), (355.2, True)])
def test_where_the_packets_cannot_tell_the_distance_from_the_link_in_use_decides(measured_us, adopted):
    """A tie over TIE_FRAMES frames: a measurement 3 % off is likelier the fit's error near a null, one 20 %
    off a declared figure that is wrong."""
    g, m = _gate(), _link(measured_us)
    g.links(DECLARED, m)
    for _ in range(CalibrationGate.TIE_FRAMES - 1):
        assert g.record(2.0, 2.0) is None
    assert g.record(2.0, 2.0) and g.in_use == (m if adopted else DECLARED)


@pytest.mark.parametrize("measured_us, adopted", [(450.0, False), (520.0, True)])
def test_with_nothing_in_view_the_distance_decides_after_max_frames(measured_us, adopted):
    g, m = _gate(), _link(measured_us)
    g.links(DECLARED, m)
    for _ in range(CalibrationGate.MAX_FRAMES - 1):
        assert g.record(0.0, 0.0) is None
    verdict = g.record(0.0, 0.0)
    assert "no packet either way" in verdict and g.in_use == (m if adopted else DECLARED)


def test_a_new_declared_exposure_starts_over_and_a_jittering_one_does_not():
    g, m = _gate(), _link(520.0)
    g.links(DECLARED, m)
    g.record(0.0, 2.0)
    assert g.in_use == m
    jitter = _link(445.0)  # the camera's metadata moved by 0.2 %: the calibrated link stays in use
    assert g.links(jitter, m) == (m, None)
    new = _link(600.0)
    assert g.links(new, new) == (new, None) and g.in_use == new and g.verified == new


def test_a_chip_time_off_by_more_than_a_part_in_a_thousand_is_a_trial():
    g, m = _gate(), _link(444.0, DECLARED.symbol_us * 1.002)
    assert g.links(DECLARED, m) == (DECLARED, m)
    g.record(0.0, 2.0)
    m2 = _link(446.0, DECLARED.symbol_us * 1.0025)  # within 1 % and 0.1 % of the link that won: no new trial
    assert g.links(DECLARED, m2) == (m2, None)


def test_a_small_source_near_the_four_bit_null_keeps_its_declared_exposure(tmp_path, caplog):
    """IMX477, 788.7 µs declared and true (ESR 8.35), a source over 35-75 % of the rows, 40 frames, 20 dB:
    5 packets wholly in view (90 data bits).  The first frame's fit said 584 µs and a chip period 2.9 %
    long, at a confidence of 0.94; decoded with that, all 5 packets were lost."""
    caplog.set_level(logging.INFO, logger="occ-rx")
    score, cam, _ = decode_other_camera(tmp_path, "imx477-2028x1080", 785.0, seed=133, frames=40,
                                        source_rows=(0.35, 0.75))
    assert abs(cam.exp - 788.667) < 0.01 and score.bits == 90
    assert score.missed == 0 and score.false_packets == 0 and score.errors == 0, score.describe()
    assert any("not used" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("camera, seed, bits", [("imx219-1080p", 33, 1_620), ("imx477-2028x1080", 133, 1_134)])
def test_a_dim_off_level_near_the_four_bit_null_keeps_its_declared_exposure(tmp_path, camera, seed, bits):
    """An LED whose "off" is 25 % of "on", at 794 µs (IMX219, ESR 8.4) and 789 µs (IMX477, ESR 8.35), 40
    frames, 20 dB.  The calibration drifted 1-3 % low over the first frames, and that cost 1-2 packets
    (9-18 errors); the declared exposure decodes every packet."""
    score, _, _ = decode_other_camera(tmp_path, camera, 785.0, seed=seed, frames=40, extinction=0.25)
    assert score.bits == bits
    assert score.missed == 0 and score.false_packets == 0 and score.errors == 0, score.describe()
