"""``cae+mlse`` (receiver/second_look.py): the CAE over the whole ROI, then mlse over only the rows where the
ROI's packet train shows a packet missing.  Packets follow each other back to back (docs/spec.md,
section 1), so the decoded packets say where the others start."""

from __future__ import annotations

import math

import numpy as np
import pytest

from receiver.decoder import DecodeResult, PacketDecoder
from receiver.equalizers import make_equalizer, model_topology, split_name
from receiver.phy import exposure as expo
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.second_look import FlipCheck, SecondLook, missing_slots, segments
from receiver.tools.grid import FrameStore, Point, row_periods
from receiver.tools.scoring import score_packets
from receiver.types import Packet, RoiSignal

FRAMING = Framing(data_bits=18)
LINK = LinkParams(exposure_us=285.0)  # IMX219 1080p, 5 rows a chip
LENGTH = FRAMING.chips * LINK.rows_per_chip
BIT = 2 * LINK.rows_per_chip


def test_names():
    assert split_name("cae+mlse") == ("cae", "mlse") and split_name("mlse") == ("mlse", None)
    assert model_topology("cae+mlse") == model_topology("cae")


def test_the_slots_without_a_packet_are_the_ones_missing():
    lit = (10.0, 982.0)
    train = [50.6 + k * LENGTH for k in range(4)]  # three whole packets fit; the fourth runs past the lit rows
    got = missing_slots([train[1]], LENGTH, BIT, lit)
    assert got.expected == 3 and np.allclose(got.missing, [train[0], train[2]])
    assert missing_slots(train[:3], LENGTH, BIT, lit).missing == []
    # a packet a third of a bit off its slot is that slot's packet, not a missing one
    assert missing_slots([train[0] + BIT / 3, train[1], train[2]], LENGTH, BIT, lit).missing == []
    assert missing_slots([], LENGTH, BIT, lit).missing == []


def test_slots_follow_a_chip_time_slightly_off_from_their_nearest_packet():
    lit = (0.0, 2000.0)
    long = LENGTH * 1.003  # the true chip time 0.3 % longer than the link's
    train = [5.0 + k * long for k in range(6)]
    got = missing_slots(train[:2] + train[3:], LENGTH, BIT, lit)
    assert len(got.missing) == 1 and abs(got.missing[0] - train[2]) < BIT / 4


def test_segments_pad_and_merge():
    assert segments([100.0], 300.0, 40.0, 1000) == [(60, 440)]
    assert segments([100.0, 400.0], 300.0, 40.0, 1000) == [(60, 740)]  # touching: one segment
    assert segments([10.0, 900.0], 50.0, 40.0, 1000) == [(0, 100), (860, 990)]


def _frames(camera: str, exposure_us: float, snr_db: float):
    rp = row_periods([camera])[camera]
    return FrameStore(Point(exposure_us, rp, camera), 8000).get(snr_db)


def _run(method: str, frames, cfg):
    dec = FrameDecoder(cfg.scene(), equalizer=method)
    truth, got = [], []
    for frame, tr in frames:
        truth += tr
        got += [p.to_dict() for p in dec.decode(frame).packets]
    return score_packets(truth, got), dec


@pytest.mark.parametrize("camera, exposure_us", [("ov5647-1080p", 485.0), ("imx708-2304x1296", 710.0)])
def test_the_packets_cae_loses_are_found_by_the_second_look(camera, exposure_us):
    """occ-rx validate's scenes at 25 dB (at least 8,000 data bits, about 200 frames): the CAE alone loses a
    packet or two there (BER 2.0e-3 and 1.2e-3 in the shipped table, above the 1e-3 it asks for); mlse over
    those packets' rows finds them, and the second look runs on a few frames only.  (The cases before
    session 18, IMX477 2028x1080 410 us and IMX219 485 us, lose none with its family; at 25 dB the low and mid
    bands lose packets only at the null of ESR 4.07, 385 us, where cae+mlse loses some too.)"""
    frames, cfg = _frames(camera, exposure_us, 25.0)
    alone, _ = _run("cae", frames, cfg)
    both, dec = _run("cae+mlse", frames, cfg)
    assert alone.bits == both.bits >= 8_000
    assert alone.missed >= 1, alone.describe()
    assert both.missed == 0 and both.errors == 0 and both.false_packets == 0, both.describe()
    assert 1 <= dec.second_look.looks <= 10 and dec.second_look.found == alone.missed


def test_a_frame_without_packets_is_looked_at_whole_only_while_the_scene_sends():
    link = LinkParams(exposure_us=210.0)
    rows = 700  # a packet is 300 rows: a packet at row 20 leaves one whole slot, at 320
    roi = _rows(link, ["0" * 18], 20.0, rows, noise=0.0)[0]  # that packet's light, and none after it
    calls = []

    class Counting:
        name = "counting"

        def equalize(self, sub):
            calls.append(sub.rows)
            return make_equalizer("none").equalize(sub)

    dec = PacketDecoder(link, FRAMING)
    look = SecondLook()
    empty = DecodeResult()
    assert look.fill(roi, empty, Counting(), dec, 0) is empty and calls == []  # never a packet: no look
    one = DecodeResult([Packet(frame=1, row=20, data_bits="0" * 18, data_hex="000000", score=1.0, row_exact=20.0)])
    look.fill(roi, one, Counting(), dec, 1)  # a packet: the train's other slot in the lit rows is looked at
    assert len(calls) == 1
    calls.clear()
    for k in range(SecondLook.RECENT_FRAMES):  # frames without packets right after: whole lit rows
        look.fill(roi, empty, Counting(), dec, 2 + k)
    assert calls == [rows] * SecondLook.RECENT_FRAMES
    look.fill(roi, empty, Counting(), dec, 9)  # and then no more
    assert len(calls) == SecondLook.RECENT_FRAMES


def test_a_frame_without_packets_carries_the_last_train_over_by_its_timestamp():
    """The rows run on at one per row period between frames, the packets at one per packet length: the
    last frame's train says where this frame's packets lie, and a frame that holds no whole packet (a
    packet 300 rows long, 500 lit rows) is not looked at."""
    link = LinkParams(exposure_us=210.0)  # 18.904 us rows, 300-row packets
    dec = PacketDecoder(link, FRAMING)
    calls = []

    class Counting:
        name = "counting"

        def equalize(self, sub):
            calls.append((sub.row0, sub.rows))
            return make_equalizer("none").equalize(sub)

    def roi(rows):  # the packet at row 20's light (its flip check finds nothing to doubt), and none after it
        return _rows(link, ["0" * 18], 20.0, rows, noise=0.0)[0]

    look = SecondLook()
    one = DecodeResult([Packet(frame=0, row=20, data_bits="0" * 18, data_hex="000000", score=1.0, row_exact=20.0)])
    look.fill(roi(320), one, Counting(), dec, 0, timestamp_ns=0)  # no other whole slot in 320 rows
    assert calls == []
    ns_per_row = link.row_period_us * 1e3
    look.fill(roi(700), DecodeResult(), Counting(), dec, 1, timestamp_ns=int(round(150 * ns_per_row)))
    # 150 rows on: the train's phase is (20 - 150) mod 300 = 170; slot 170 (to 470) is in view, 470 is not
    assert len(calls) == 1
    a, rows = calls[0]
    pad = link.exposure_us / link.row_period_us + 3 * 2 * link.rows_per_chip
    assert a == pytest.approx(170 - pad, abs=1.5) and a + rows == pytest.approx(470 + pad, abs=1.5)
    calls.clear()
    look.fill(roi(500), DecodeResult(), Counting(), dec, 2, timestamp_ns=int(round(70 * ns_per_row)))
    assert calls == []  # phase (20 - 70) mod 300 = 250: 250 to 550 runs past the 500 lit rows, -50 starts before


def _rows(link: LinkParams, datas: list[str], start: float, n_rows: int, noise: float, seed: int = 0,
          framing: Framing = FRAMING) -> tuple[RoiSignal, list[float]]:
    """An ROI showing packets with these data bits back to back from ROI row ``start`` through the exposure
    model (receiver.phy.exposure), 16 columns with noise of ``noise`` rms each; and the packets' starts."""
    chips = np.concatenate([framing.packet_chips(np.array([int(b) for b in d], np.uint8)) for d in datas])
    light = expo.integrate_rows(chips.astype(float), start, link.rows_per_chip, np.arange(n_rows, dtype=float),
                                link.exposure_us / link.row_period_us)
    rng = np.random.default_rng(seed)
    px = (0.1 + 0.8 * light)[:, None] + noise * rng.standard_normal((n_rows, 16))
    roi = RoiSignal(px.astype(np.float32), row0=0, link=link, lit=(0, n_rows))
    return roi, [start + k * framing.chips * link.rows_per_chip for k in range(len(datas))]


@pytest.mark.parametrize("exposure_us", [130.0, 444.0, 668.0])  # ESR 1.4, 4.7, 7.1 at 5 rows a chip
def test_the_flip_check_tells_a_wrong_bit_from_the_rows(exposure_us):
    """The packets' own rows, through the exposure model, against their data and against each single wrong
    payload bit: about -1 for the data they show, over 0 for every one-bit error (3 packets x 24 payload bits
    each, 20 dB a pixel).  Unusable or unlit rows are left out, and a packet with too few rows gives no
    evidence; rows that do not follow the packet at all (a flat ROI) are doubted."""
    link = LinkParams(exposure_us=exposure_us)
    rng = np.random.default_rng(1)
    datas = ["".join(map(str, rng.integers(0, 2, 18))) for _ in range(4)]
    roi, starts = _rows(link, datas, 7.3, 1000, noise=0.08)
    dec = PacketDecoder(link, FRAMING)
    h = len(FRAMING.header)
    bits = slice(h, h + FRAMING.payload_bits)
    check = FlipCheck()
    shown = check.evidence(roi, np.array(starts[:3]), dec.chips_of(datas[:3]), bits)
    assert (shown < -0.5).all(), shown
    for k in range(3):
        wrong = [d[:j] + "10"[int(d[j])] + d[j + 1 :] for d in datas[k : k + 1] for j in range(18)]
        got = check.evidence(roi, np.full(len(wrong), starts[k]), dec.chips_of(wrong), bits)
        assert (got > 0).all(), (k, got)
    # rows not usable, or outside the lit rows, do not count: the same verdicts from the rest
    gap = math.ceil(starts[1])
    roi.valid[gap + 40 : gap + 120] = False
    roi.lit = (0, int(starts[2] + 0.6 * FRAMING.chips * link.rows_per_chip))
    assert (check.evidence(roi, np.array(starts[:3]), dec.chips_of(datas[:3]), bits) < -0.5).all()
    assert check.evidence(roi, np.array([starts[3]]), dec.chips_of(datas[3:]), bits)[0] == -np.inf  # unlit
    flat = RoiSignal(np.full((1000, 16), 0.5, np.float32), row0=0, link=link)
    assert check.evidence(flat, np.array(starts[:1]), dec.chips_of(datas[:1]), bits)[0] == np.inf


def test_a_doubtful_packet_is_read_again_and_the_second_reading_wins():
    """A first-look packet scoring below DOUBT_SCORE (the CAE's packets with wrong bits on the other camera
    model scored mostly below 0.9) has its slot read by the second equalizer, whose packet there replaces
    it; a sure packet is never looked at again."""
    link = LinkParams(exposure_us=210.0)
    dec = PacketDecoder(link, FRAMING)
    rows = 320

    class Reader:  # stands in for mlse: its packets are those the decoder finds in its output
        name = "reader"

        def __init__(self):
            self.calls = []

        def equalize(self, sub):
            self.calls.append((sub.row0, sub.rows))
            return make_equalizer("none").equalize(sub)

    # the sure packet's own light in the rows: its flip check finds nothing to doubt either
    shown, _ = _rows(link, ["0" * 18], 10.0, rows, noise=0.0)
    sure = Packet(frame=0, row=10, data_bits="0" * 18, data_hex="000000", score=0.99, row_exact=10.0)
    reader = Reader()
    out = SecondLook().fill(shown, DecodeResult([sure]), reader, dec, 0)
    assert reader.calls == [] and out.packets == [sure]
    roi = RoiSignal(np.full((rows, 16), 0.5, np.float32), row0=0, link=link, lit=(0, rows))
    unsure = Packet(frame=0, row=10, data_bits="1" * 18, data_hex="03ffff", score=0.7, row_exact=10.0)
    reader = Reader()
    look = SecondLook()
    # a flat ROI decodes to nothing: the doubtful packet is kept (the reference could not read it either)
    out = look.fill(roi, DecodeResult([unsure]), reader, dec, 0)
    assert len(reader.calls) == 1 and out.packets == [unsure] and look.replaced == 0


def test_on_the_other_camera_the_cae_packets_it_doubts_are_read_again(tmp_path):
    """benchmarks/other_camera.py (a camera model that is not occ-sim), IMX219 1080p at 470 µs (ESR 5.0), 20 dB,
    60 frames, 2,412 data bits: the chain-block -mid alone published 3 packets with wrong bits, scoring
    0.65-0.81, and the second look read those slots with mlse and published none. The recurrent -mid of
    session 16 publishes none there on its own either (nor at 460, 485 or 510 us); the second look must
    keep it so, and lose no packet the CAE found."""
    from other_camera_support import decode_other_camera

    from receiver.pipeline import FrameDecoder as FD

    def run(method):
        return decode_other_camera(tmp_path / method, "imx219-1080p", 470.0, seed=10_013, frames=60,
                                   decoder=lambda scene: FD(scene, equalizer=method, calibrate_every=30))[0]

    alone, both = run("cae"), run("cae+mlse")
    assert alone.bits == both.bits == 2_412
    assert alone.packet_errors == 0 and alone.false_packets == 0, alone.describe()
    assert both.packet_errors == 0 and both.false_packets == 0 and both.missed <= alone.missed, both.describe()


def test_on_the_other_camera_a_sure_packet_with_a_wrong_bit_is_read_again(tmp_path, monkeypatch):
    """benchmarks/other_camera.py, IMX708 1080p at 668 µs (ESR 7.07) under 100 Hz full-depth room flicker,
    20 dB, 40 frames, 1,242 data bits, decoded by ``occ-rx --replay --equalizer cae+mlse`` (what auto ran there
    with session 19's table: the recurrent family).  The CAE published one packet with a wrong data bit at a
    score of 0.97, over DOUBT_SCORE; its
    rows fit that bit flipped better (flip evidence 0.51, the capture's right packets -0.14 and below), so it
    is read again by mlse, whose reading is right.  Without the flip check the wrong packet is published."""
    import contextlib
    import io

    from benchmarks.other_camera import OtherCamera
    from receiver.phy.sensors import SENSORS
    from receiver.service.cli import main as occ_rx
    from receiver.tools.scoring import score_files

    mode = SENSORS["imx708-1080p"]
    cap = tmp_path / "cap"
    OtherCamera(mode.row_period_us, 660.0, mode.exposure_step_us, 20.0, FRAMING, seed=250,
                flicker=1.0).write(cap, 40, "imx708-1080p")

    def decode(name):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert occ_rx(["--replay", str(cap), "--log-level", "error", "--equalizer", "cae+mlse"]) == 0
        (tmp_path / name).write_text(out.getvalue())
        return score_files(cap, tmp_path / name)

    s = decode("out.jsonl")
    assert s.bits == 1_242
    assert s.errors == 0 and s.missed == 0 and s.false_packets == 0, s.describe()
    monkeypatch.setattr(SecondLook, "FLIP_DOUBT", float("inf"))
    without = decode("without.jsonl")
    assert without.packet_errors == 1 and without.false_packets == 0, without.describe()


def test_the_flip_check_runs_only_where_the_exposure_smears_bits_together(monkeypatch):
    """Below FLIP_ESR (ESR 3) no CAE packet with wrong bits and a sure score has been seen: the check is not
    paid there; at ESR 4.7 every sure packet is checked."""
    calls = []
    original = FlipCheck.evidence

    def counting(self, roi, starts, chips, bits):
        calls.append(roi.link.esr)
        return original(self, roi, starts, chips, bits)

    monkeypatch.setattr(FlipCheck, "evidence", counting)
    for exposure_us, checked in ((210.0, False), (444.0, True)):
        link = LinkParams(exposure_us=exposure_us)
        roi, starts = _rows(link, ["0" * 18], 20.0, 700, noise=0.0)
        sure = Packet(frame=0, row=20, data_bits="0" * 18, data_hex="000000", score=0.99, row_exact=starts[0])
        assert SecondLook().doubtful(roi, [sure], PacketDecoder(link, FRAMING)) == []
        assert bool(calls) == checked and (link.esr >= SecondLook.FLIP_ESR) == checked
        calls.clear()
