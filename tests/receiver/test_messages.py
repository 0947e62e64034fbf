"""The message layer: records, RS blocks, packet CRC, reassembly, duplicates, integrity."""

from __future__ import annotations

import random

import numpy as np
import pytest

from receiver.messages.codec import MessageError, MessageReceiver, encode_messages, parse_packet
from receiver.messages.crc import crc_bits
from receiver.messages.profile import PROFILES, ProfileError, get_profile, model
from receiver.types import Packet

SIZES = (1, 2, 100, 1024)


def _feed(rx, bits, t0_ns=0, step_ns=8_000_000, keep=lambda i: True):
    out = []
    for i, b in enumerate(bits):
        if keep(i):
            out += rx.push(Packet(frame=i, row=0, data_bits=b, data_hex="", timestamp_ns=t0_ns + i * step_ns))
    return out


@pytest.mark.parametrize("name", sorted(PROFILES))
def test_every_size_survives_lost_packets_once(name):
    prof = get_profile(name)
    msgs = [bytes(random.Random(n).randbytes(n)) for n in SIZES]
    bits = encode_messages(msgs, prof)
    assert all(len(b) == prof.data_bits for b in bits)
    rx = MessageReceiver(prof)
    # keep 1 packet in 3 (the loss of the camera's blind time and the source's edges), in a
    # pattern that lands on every shard index; then the same cycle twice more (a beacon)
    out = []
    for cycle in range(3):
        out += _feed(rx, bits, t0_ns=cycle * len(bits) * 8_000_000, keep=lambda i: (i * 7 + cycle) % 3 == 0)
    assert sorted((m.msg_id, m.data) for m in out) == sorted(enumerate(msgs))
    assert rx.stats.bad_records == 0


def test_message_errors():
    prof = get_profile("h75")
    with pytest.raises(MessageError, match="empty"):
        encode_messages([b""], prof)
    with pytest.raises(MessageError, match="limit of 1024"):
        encode_messages([bytes(1025)], prof)
    with pytest.raises(MessageError, match="no message"):
        encode_messages([], prof)
    with pytest.raises(ProfileError, match="unknown profile"):
        get_profile("h10")
    with pytest.raises(ProfileError, match="multiple of 8"):
        type(prof)("bad", data_bits=27, seq_bits=2, index_bits=6, crc_bits=2, k=4, n=8)


def test_packet_crc_catches_every_single_bit_error():
    prof = get_profile("h90")
    bits = encode_messages([b"integrity"], prof)[:8]
    for b in bits:
        assert parse_packet(b, prof) is not None
        arr = list(b)
        for i in range(len(arr)):
            flipped = arr.copy()
            flipped[i] = "1" if arr[i] == "0" else "0"
            assert parse_packet("".join(flipped), prof) is None
    # a 2-bit error passes a 3-bit CRC at this length about 1 time in 7 (its period is 7): the
    # message's CRC-32 is what stops those (test_random_packets_never_publish_a_message)
    rng = np.random.default_rng(0)
    passed = 0
    for _ in range(700):
        b = (np.frombuffer(bits[0].encode(), np.uint8) - 48).copy()
        i, j = rng.choice(b.size, 2, replace=False)
        b[[i, j]] ^= 1
        passed += parse_packet("".join(map(str, b)), prof) is not None
    assert 40 < passed < 160
    assert crc_bits(np.zeros(10, np.uint8), 3).any()  # the all-ones start: an all-zero packet fails


def test_random_packets_never_publish_a_message():
    """20,000 random 27-bit packets (what a receiver decodes from noise or a wrong transmitter):
    some pass the 3-bit CRC (1 in 8) and even fill blocks, but the CRC-32 publishes nothing."""
    prof = get_profile("h90")
    rng = np.random.default_rng(1)
    rx = MessageReceiver(prof)
    pk = rng.integers(0, 2, (20_000, prof.data_bits))
    out = _feed(rx, ["".join(map(str, p)) for p in pk], step_ns=1_000_000)
    assert out == []
    assert rx.stats.bad_packets > 16_000  # 7 in 8 fail the packet CRC
    assert rx.stats.packets == 20_000


def test_wrong_framing_publishes_nothing():
    """A receiver configured with another profile (its packets cut at other lengths, as a receiver
    with the wrong data_bits would decode them) gets no message."""
    sent = encode_messages([b"hello", bytes(300)], get_profile("h90"))
    for other in ("h50",):
        prof = get_profile(other)
        rx = MessageReceiver(prof)
        # the same chips read with the other packet length: regroup the data bits
        stream = "".join(sent)
        cut = [stream[i:i + prof.data_bits] for i in range(0, len(stream) - prof.data_bits, prof.data_bits)]
        assert _feed(rx, cut * 3) == []
    # h75's reader of h90's packets (same length, other k): a block read with the wrong k is wrong
    # unless it came from the systematic shards alone; records that are wrong fail their CRC-32.
    # What it publishes (here "hello", whose record lies in the first 11 shards) is intact.
    rx = MessageReceiver(get_profile("h75"))
    out = _feed(rx, sent * 3)
    assert all(m.data in (b"hello", bytes(300)) for m in out)
    assert rx.stats.bad_records + rx.stats.failed_decodes + rx.stats.gaps > 0


def test_bounded_buffer_and_timeout():
    prof = get_profile("h75")
    rx = MessageReceiver(prof, max_pending=2, timeout_s=0.5)
    bits = encode_messages([bytes(200)], prof)
    # one shard from each of 4 blocks: only 2 wait
    for j in range(4):
        rx.push(Packet(0, 0, bits[j * prof.n], "", j * 1000))
    assert rx.pending_blocks == 2
    rx.expire(10**9)
    assert rx.pending_blocks == 0 and rx.stats.dropped_blocks == 4


def test_model_says_why_40_percent_of_the_raw_limit_is_out_of_reach():
    """The whole-packet ceiling: even with zero message overhead, the SPEC framing at 5 rows a chip
    and a source over 90 % of 1080 rows carries at most about 38 % of rows x fps / 2 / rows per chip."""
    best = 0.0
    for d in range(3, 60, 3):
        from receiver.phy.framing import Framing

        rows_pkt = Framing(data_bits=d).chips * 94.5 / 18.904
        best = max(best, max(0.0, 972 / rows_pkt - 1) * d * 30)
    raw = 1080 * 30 / 2 / (94.5 / 18.904)
    assert 0.37 < best / raw < 0.40
    m = model(get_profile("h90"), 972)
    assert m["expected_shards"] > 1.2 * m["k"]
