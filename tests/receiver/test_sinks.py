"""Sinks and KISS framing: exact bytes, bounded queue arithmetic, stdout."""

from __future__ import annotations

import io
import time

import pytest

from receiver.io import kiss
from receiver.io.sinks import SerialSink, SinkError, StdoutSink, encode_packet
from receiver.types import Packet

P = Packet(frame=3, row=143, data_bits="0" * 40 + "11", data_hex="0000000000c0", timestamp_ns=5, score=0.9)


def test_kiss_escapes_and_frames():
    assert kiss.encode(b"AB") == bytes([0xC0, 0x00, 0x41, 0x42, 0xC0])
    # FEND and FESC inside the payload are escaped, nothing else is
    assert kiss.encode(bytes([0xC0, 0xDB, 0xDC, 0x01])) == bytes(
        [0xC0, 0x00, 0xDB, 0xDC, 0xDB, 0xDD, 0xDC, 0x01, 0xC0])
    assert kiss.encode(b"x", port=2)[1] == 0x20
    with pytest.raises(kiss.KissError):
        kiss.encode(b"x", port=16)


def test_kiss_decoder_round_trip_in_pieces():
    payloads = [bytes([0xC0, 0xDB, 0x00]), b"", b"hello", bytes(range(256))]
    stream = b"".join(kiss.encode(p) for p in payloads if p) + bytes([0xC0, 0xC0])
    dec = kiss.KissDecoder()
    frames = []
    for i in range(0, len(stream), 7):  # bytes arrive in arbitrary chunks
        frames += dec.feed(stream[i:i + 7])
    assert [f[2] for f in frames] == [p for p in payloads if p]
    assert all(f[:2] == (0, 0) for f in frames) and dec.errors == 0
    assert dec.feed(bytes([0xC0, 0x00, 0xDB, 0x41, 0xC0])) == [] and dec.errors == 1


def test_encode_packet_formats():
    assert encode_packet(P, "jsonl") == P.to_json_line().encode()
    assert encode_packet(P, "jsonl").endswith(b"\n") and encode_packet(P, "jsonl").count(b"\n") == 1
    # the data bytes contain 0xC0 (FEND): escaped on the wire
    assert encode_packet(P, "kiss") == bytes([0xC0, 0x00, 0, 0, 0, 0, 0, 0xDB, 0xDC, 0xC0])
    with pytest.raises(SinkError, match="unknown serial format"):
        encode_packet(P, "xml")


def test_stdout_sink_writes_lines():
    out = io.StringIO()
    s = StdoutSink(out)
    s.publish(P)
    s.publish(P)
    assert out.getvalue() == P.to_json_line() * 2 and s.written == 2


def test_queue_bounds_are_exact_while_the_port_is_missing(tmp_path):
    sink = SerialSink(str(tmp_path / "ttyGONE"), capacity=4, backoff_initial=0.01, backoff_max=0.02)
    try:
        for i in range(11):
            sink.publish(P)
        assert sink.pending == 4 and sink.dropped == 7
        time.sleep(0.1)
        assert sink.failures >= 2 and not sink.connected and sink.sent == 0
    finally:
        t0 = time.monotonic()
        sink.close(timeout=0.2)
        assert time.monotonic() - t0 < 2.0  # the flush is bounded
    assert sink.lost_at_exit == 4
    assert "dropped 7" in sink.info()


def test_bad_sink_settings():
    with pytest.raises(SinkError):
        SerialSink("/dev/null", fmt="binary")
    with pytest.raises(SinkError):
        SerialSink("/dev/null", capacity=0)
