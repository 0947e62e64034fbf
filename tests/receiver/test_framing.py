"""Link parameters, the paper's framing with bit stuffing, and the Manchester code."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from receiver.phy import manchester
from receiver.phy.framing import Framing, FramingError, bits_to_hex, bits_to_str
from receiver.phy.link import LinkError, LinkParams

FAST = settings(max_examples=60, deadline=None)


@st.composite
def framing_and_data(draw, n_packets: int = 1):
    k = draw(st.integers(1, 6))
    n = draw(st.integers(1, 64))
    fr = Framing(header="1" * (k + 2), data_bits=n, stuff_every=k, trailer="0")
    data = [np.array(draw(st.lists(st.integers(0, 1), min_size=n, max_size=n)), dtype=np.uint8)
            for _ in range(n_packets)]
    return fr, data


def test_paper_framing_sizes():
    fr = Framing()
    assert (fr.payload_bits, fr.line_bits, fr.chips) == (56, 62, 124)
    assert fr.stuffed_positions.tolist() == list(range(3, 56, 4))


@FAST
@given(framing_and_data())
def test_stuff_destuff_round_trip(case):
    fr, (data,) = case
    payload = fr.stuff(data)
    assert payload.size == fr.payload_bits
    out = fr.destuff(payload)
    assert out.ok and out.violations == ()
    np.testing.assert_array_equal(out.data, data)
    h, p, t = fr.split_line_bits(fr.packet_bits(data))
    assert bits_to_str(h) == fr.header and bits_to_str(t) == fr.trailer
    np.testing.assert_array_equal(p, payload)


@FAST
@given(st.lists(st.integers(0, 1), min_size=42, max_size=42))
def test_paper_round_trip_through_chips(bits):
    fr = Framing()
    data = np.array(bits, dtype=np.uint8)
    chips = fr.packet_chips(data)
    assert chips.size == fr.chips
    line = manchester.hard_bits(chips)
    _, payload, _ = fr.split_line_bits(line)
    np.testing.assert_array_equal(fr.destuff(payload).data, data)


def _one_runs(bits: np.ndarray) -> list[tuple[int, int]]:
    """(start, length) of every maximal run of ones."""
    b = np.concatenate([[0], bits, [0]]).astype(int)
    d = np.diff(b)
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    return list(zip(starts.tolist(), (ends - starts).tolist()))


@FAST
@given(framing_and_data(n_packets=4))
def test_header_pattern_only_at_real_headers(case):
    """Back-to-back packets: a run of ones as long as the header starts only where a header does."""
    fr, datas = case
    stream = np.concatenate([fr.packet_bits(d) for d in datas])
    headers = {i * fr.line_bits for i in range(len(datas))}
    for start, length in _one_runs(stream):
        if length >= len(fr.header):
            assert start in headers
    for d in datas:  # and never inside a payload
        runs = _one_runs(fr.stuff(d))
        assert all(length < len(fr.header) for _, length in runs)
        assert max((length for _, length in runs), default=0) <= fr.stuff_every + 1


@FAST
@given(framing_and_data())
def test_every_stuffed_bit_error_is_detected(case):
    fr, (data,) = case
    payload = fr.stuff(data)
    for pos in fr.stuffed_positions:
        bad = payload.copy()
        bad[pos] ^= 1
        assert fr.destuff(bad).violations == (int(pos),)
        # the data bit the stuffed bit complements is checked by it too
        bad = payload.copy()
        bad[pos - 1] ^= 1
        assert fr.destuff(bad).violations == (int(pos),)


def test_unchecked_data_bits_are_not_flagged():
    """Only the bit before each stuffed bit is covered: the check is exactly what it claims."""
    fr = Framing()
    payload = fr.stuff(np.zeros(42, np.uint8))
    covered = set(fr.stuffed_positions.tolist()) | set((fr.stuffed_positions - 1).tolist())
    for pos in range(fr.payload_bits):
        bad = payload.copy()
        bad[pos] ^= 1
        assert bool(fr.destuff(bad).violations) == (pos in covered)


def test_double_error_in_one_check_is_not_detected():
    fr = Framing()
    payload = fr.stuff(np.zeros(42, np.uint8))
    payload[[2, 3]] ^= 1
    assert fr.destuff(payload).ok


def test_no_stuffing():
    fr = Framing(stuff_every=0, data_bits=8)
    d = np.array([1, 1, 1, 1, 1, 1, 0, 1], np.uint8)
    np.testing.assert_array_equal(fr.stuff(d), d)
    assert fr.destuff(d).ok and fr.payload_bits == 8


def test_dict_round_trip():
    fr = Framing(header="1111111", data_bits=20, stuff_every=4, trailer="00")
    assert Framing.from_dict(fr.to_dict()) == fr
    assert Framing.from_dict({"data_bits": 10, "extra": 1}) == Framing(data_bits=10)


@pytest.mark.parametrize("kw,message", [
    ({"header": ""}, "header must not be empty"),
    ({"header": "11a11"}, "header must be a string of 0 and 1"),
    ({"trailer": "2"}, "trailer must be a string of 0 and 1"),
    ({"data_bits": 0}, "data_bits must be a positive integer"),
    ({"data_bits": 4.5}, "data_bits must be a positive integer"),
    ({"stuff_every": -1}, "stuff_every must be a non-negative integer"),
    ({"manchester_convention": "thomas"}, "only 'ieee802.3'"),
])
def test_invalid_framing(kw, message):
    with pytest.raises(FramingError, match=message):
        Framing(**kw)


def test_wrong_lengths_are_clear_errors():
    fr = Framing()
    with pytest.raises(FramingError, match="expected 42 data bits, got 41"):
        fr.stuff(np.zeros(41))
    with pytest.raises(FramingError, match="expected 56 payload bits, got 55"):
        fr.destuff(np.zeros(55))
    with pytest.raises(FramingError, match="expected 62 line bits"):
        fr.split_line_bits(np.zeros(3))
    with pytest.raises(FramingError, match="framing must be an object"):
        Framing.from_dict("paper")


def test_bits_to_hex():
    assert bits_to_hex(np.array([1, 0, 1, 0, 1, 1, 1, 1, 1])) == "af80"
    assert bits_to_str(np.array([0, 1, 1])) == "011"


# ----------------------------------------------------------------------------- Manchester
def test_manchester_ieee_convention():
    np.testing.assert_array_equal(manchester.encode([0, 1, 1]), [1, 0, 0, 1, 0, 1])
    np.testing.assert_array_equal(Framing().sync_chips()[:4], [1, 0, 0, 1])  # trailer 0, header 1


@FAST
@given(st.lists(st.integers(0, 1), min_size=1, max_size=200), st.floats(0.1, 10.0))
def test_manchester_decisions(bits, scale):
    b = np.array(bits, np.uint8)
    chips = manchester.encode(b) * scale + 0.3  # any gain and offset
    np.testing.assert_array_equal(manchester.hard_bits(chips), b)
    soft = manchester.soft_bits(chips)
    np.testing.assert_allclose(soft, np.where(b == 1, scale, -scale))


def test_manchester_soft_margin_and_noise():
    rng = np.random.default_rng(1)
    b = rng.integers(0, 2, 5000).astype(np.uint8)
    chips = manchester.encode(b) + rng.normal(0, 0.2, 10000)
    errors = int(np.sum(manchester.hard_bits(chips) != b))
    # P(error) = Q(1 / (0.2 * sqrt 2)) = 2.0e-4: expect ~1 in 5,000 bits, never dozens
    assert errors <= 6
    soft = manchester.soft_bits(chips)
    assert np.all((soft > 0) == (manchester.hard_bits(chips) == 1))


def test_manchester_bad_input():
    with pytest.raises(ValueError, match="only 0 and 1"):
        manchester.encode([0, 2])
    with pytest.raises(ValueError, match="even number of chips"):
        manchester.soft_bits([1, 0, 1])


# ----------------------------------------------------------------------------- link parameters
def test_link_defaults_and_derived():
    lk = LinkParams()
    assert lk.rows_per_chip == pytest.approx(94.5 / 18.904)
    assert lk.esr == pytest.approx(444 / 94.5)
    assert lk.exposure_rows == pytest.approx(444 / 18.904)
    assert lk.with_exposure(189.0).esr == pytest.approx(2.0)
    assert LinkParams(**lk.to_dict()) == lk


@pytest.mark.parametrize("kw,message", [
    ({"row_period_us": 0}, "row_period_us must be a positive finite number"),
    ({"exposure_us": -1.0}, "exposure_us must be a positive finite number"),
    ({"symbol_us": math.nan}, "symbol_us must be a positive finite number"),
    ({"exposure_us": math.inf}, "exposure_us must be a positive finite number"),
    ({"exposure_us": "444"}, "exposure_us must be a number"),
    ({"symbol_us": True}, "symbol_us must be a number"),
    ({"row_period_us": 20_000}, "row period above 10 ms"),
    ({"exposure_us": 2e6}, "exposure above 1 s"),
    ({"symbol_us": 2.0}, "cannot resolve such chips"),
])
def test_link_validation(kw, message):
    with pytest.raises(LinkError, match=message):
        LinkParams(**kw)
