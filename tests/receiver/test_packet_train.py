"""Packets follow each other back to back (docs/spec.md, section 1): in one ROI every two packet starts
differ by a whole number of packet lengths.  A decoded packet off the train the others agree on is a
decode shifted by some bits, or a chance pass, and must not be published (``PacketDecoder._on_one_train``)."""

from __future__ import annotations

from receiver.decoder import PacketDecoder
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.types import Packet

from other_camera_support import decode_other_camera

FRAMING = Framing(data_bits=18)
LINK = LinkParams(row_period_us=29.58, exposure_us=562.0)  # OV5647: 3.19 rows a chip


def _packets(starts, scores=None):
    scores = scores or [1.0] * len(starts)
    return [(s, Packet(frame=0, row=int(round(s)), data_bits="0" * 18, data_hex="000000", score=q))
            for s, q in zip(starts, scores)]


def _kept(dec, starts, scores=None):
    return [s for s, _ in dec._on_one_train(_packets(starts, scores))]


def test_a_packet_two_bits_off_the_train_is_dropped():
    dec = PacketDecoder(LINK, FRAMING)
    length, bit = FRAMING.chips * LINK.rows_per_chip, 2 * LINK.rows_per_chip
    train = [57.0 + k * length for k in range(4)]
    assert _kept(dec, train + [train[-1] + length + 2 * bit]) == train
    assert _kept(dec, train[:2] + [train[1] + 1.2 * bit] + train[2:]) == train  # a chance pass between them


def test_packets_on_the_train_are_all_kept_with_a_chip_time_slightly_off():
    dec = PacketDecoder(LINK, FRAMING)
    length = FRAMING.chips * LINK.rows_per_chip * 1.003  # the true chip time 0.3 % longer than the link's
    train = [20.0 + k * length for k in range(5)]  # first to last: 2.3 rows of drift, 0.36 bit
    assert _kept(dec, train) == train
    assert _kept(dec, [train[0]]) == [train[0]]  # one packet: nothing to check against


def test_of_two_packets_off_each_other_the_surer_one_stays():
    dec = PacketDecoder(LINK, FRAMING)
    bit = 2 * LINK.rows_per_chip
    a = 100.0
    b = a + FRAMING.chips * LINK.rows_per_chip + 2 * bit
    assert _kept(dec, [a, b], [0.99, 0.45]) == [a]
    assert _kept(dec, [a, b], [0.45, 0.99]) == [b]


def test_the_other_camera_at_the_three_bit_null_of_an_ov5647_publishes_no_wrong_packet(tmp_path):
    """benchmarks/other_camera.py at the OV5647's 1080p timing (29.58 µs rows, 3.19 rows a chip), 562.1 µs
    (ESR 5.95), 20 dB, 40 frames, 2,916 data bits.  Two packets off the train were published: one two
    bits late with wrong data (its trailer forgiven at the source's lower edge), one a chance pass."""
    s, _, _ = decode_other_camera(tmp_path, "ov5647-1080p", 560.0, seed=28, frames=40, framing=FRAMING)
    assert s.bits == 2_916
    assert s.false_packets == 0 and s.packet_errors == 0, s.describe()
    assert s.missed <= 1, s.describe()  # the packet the shifted decode stood for is still not found


def test_the_plain_thresholds_packets_are_kept_on_a_train_they_place_less_sharply():
    """``none`` places a packet's start only to within about +-0.43 bit at ESR 2.5 (the rows are smeared
    over 2.5 chips): on occ-rx validate's IMX219 235 µs scene at 20 dB (40 frames, 1,620 data bits) two
    correct packets of one ROI lay up to 0.86 bit off each other's train, and the half-bit check dropped
    one of them in 26 of 90 packets (BER 0.14).  The threshold's Equalized allows nearly a bit."""
    from receiver.equalizers.plain import TRAIN_TOLERANCE_BITS
    from receiver.pipeline import FrameDecoder
    from receiver.tools.grid import FrameStore, Point, row_periods
    from receiver.tools.scoring import score_packets

    assert 0.86 < TRAIN_TOLERANCE_BITS < 1.0  # a decode shifted by a whole bit is still off the train
    rp = row_periods(["imx219-1080p"])["imx219-1080p"]
    frames, cfg = FrameStore(Point(235.0, rp, "imx219-1080p"), 1600).get(20.0)
    dec = FrameDecoder(cfg.scene(), equalizer="none")
    truth, got = [], []
    for frame, tr in frames:
        truth += tr
        got += [p.to_dict() for p in dec.decode(frame).packets]
    s = score_packets(truth, got)
    assert s.bits == 1_620
    assert s.missed == 0 and s.errors == 0 and s.false_packets == 0, s.describe()
    # the sharp equalizers keep the half-bit check
    dec2 = PacketDecoder(LINK, FRAMING)
    bit = 2 * LINK.rows_per_chip
    train = [57.0, 57.0 + FRAMING.chips * LINK.rows_per_chip + 0.8 * bit]
    assert _kept(dec2, train) == train[:1]
    assert [s for s, _ in dec2._on_one_train(_packets(train), TRAIN_TOLERANCE_BITS)] == train
