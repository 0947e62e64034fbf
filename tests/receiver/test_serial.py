"""The serial sink on real pseudo-terminals, read back by a pyserial consumer.

* ``occ-rx --replay`` end to end into a pty, JSON lines and KISS, byte for byte;
* the device vanishes mid-run and comes back: nothing lost within the queue's capacity,
  drops past it counted exactly.
"""

from __future__ import annotations

import json
import re
import time

import pytest
import serial

from daemon_support import NullModem, StalledReader, make_capture, read_exactly, truth_bits
from receiver.io import kiss
from receiver.service.cli import main
from receiver.io.sinks import SerialSink
from receiver.types import Packet

# the wall-clock "time" of a line (ISO 8601 UTC, always 24 characters): equal up to it
TIME = re.compile(rb'"time": "\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z"')


def _timeless(data: bytes, lines: int) -> bytes:
    out, n = TIME.subn(b'"time": "T"', data)
    assert n == lines, f"{n} time stamps in {lines} lines"
    return out


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cap") / "cap")


@pytest.fixture(scope="module")
def stdout_lines(capture):
    """What ``occ-rx --replay`` prints on standard output (the reference for the serial bytes)."""
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["--replay", str(capture), "--log-level", "warning"]) == 0
    lines = out.getvalue().splitlines(keepends=True)
    got = [(json.loads(l)["frame"], json.loads(l)["data_bits"]) for l in lines]
    truth = truth_bits(capture)
    assert len(truth) >= 12, "the test capture should hold a dozen packets"
    assert len(set(got) & set(truth)) >= len(truth) - 2, "the decoder should find the packets"
    return lines


@pytest.fixture
def modem(tmp_path):
    m = NullModem(tmp_path)
    yield m
    m.close()


@pytest.fixture
def consumer(modem):
    port = serial.Serial(modem.port_b, 115200, timeout=0.2)
    yield port
    port.close()


@pytest.mark.parametrize("fmt", ["jsonl", "kiss"])
def test_replay_to_pty_byte_for_byte(capture, stdout_lines, modem, consumer, fmt):
    if fmt == "jsonl":
        expected = "".join(stdout_lines).encode("utf-8")
    else:
        expected = b"".join(kiss.encode(bytes.fromhex(json.loads(l)["data_hex"])) for l in stdout_lines)
    code = main(["--replay", str(capture), "--serial", modem.port_a, "--serial-format", fmt,
                 "--log-level", "warning"])
    assert code == 0
    got = read_exactly(consumer, len(expected))
    time.sleep(0.2)
    got += consumer.read(4096)  # nothing more may follow
    if fmt == "jsonl":
        assert _timeless(got, len(stdout_lines)) == _timeless(expected, len(stdout_lines))
    else:
        assert got == expected
    if fmt == "kiss":
        frames = kiss.KissDecoder().feed(got)
        assert [(p, c) for p, c, _ in frames] == [(0, 0)] * len(stdout_lines)
        assert [f[2].hex() for f in frames] == [json.loads(l)["data_hex"] for l in stdout_lines]


def _packet(i: int) -> Packet:
    bits = format(i, "012b")
    return Packet(frame=i, row=10 * i, data_bits=bits, data_hex=format(int(bits + "0000", 2), "04x"))


def _wait(pred, timeout=10.0):
    end = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


def test_port_vanishes_and_comes_back(modem, consumer):
    capacity = 5
    sink = SerialSink(modem.port_a, fmt="jsonl", capacity=capacity, write_timeout=1.0,
                      backoff_initial=0.02, backoff_max=0.1)
    lines = [_packet(i).to_json_line().encode() for i in range(40)]
    try:
        for i in range(3):
            sink.publish(_packet(i))
        assert read_exactly(consumer, sum(map(len, lines[:3]))) == b"".join(lines[:3])

        # 1. unplugged; fewer packets than the queue holds arrive after reconnection, in order
        modem.unplug()
        sink.publish(_packet(3))
        _wait(lambda: not sink.connected)  # the write of packet 3 failed: it waits in flight
        for i in range(4, 3 + capacity):
            sink.publish(_packet(i))
        time.sleep(0.3)  # several reopen attempts fail meanwhile
        assert sink.dropped == 0 and sink.pending == capacity
        modem.replug()
        # the failed write took no byte (the port was gone): no separator, each packet exactly once
        want = b"".join(lines[3:3 + capacity])
        assert read_exactly(consumer, len(want)) == want
        _wait(lambda: sink.pending == 0)
        assert sink.reconnects == 1

        # 2. unplugged again; 12 more packets than fit: exactly 12 dropped, the oldest waiting ones
        modem.unplug()
        first = 3 + capacity
        sink.publish(_packet(first))
        _wait(lambda: not sink.connected)
        extra = 12
        for i in range(first + 1, first + capacity + extra):
            sink.publish(_packet(i))
        assert sink.dropped == extra
        modem.replug()
        kept = [first] + list(range(first + extra + 1, first + capacity + extra))  # in flight + newest
        want = b"".join(lines[i] for i in kept)
        assert read_exactly(consumer, len(want)) == want
        _wait(lambda: sink.pending == 0)
        assert sink.sent == 3 + capacity + capacity and sink.dropped == extra
    finally:
        sink.close(1.0)
    assert sink.lost_at_exit == 0
    time.sleep(0.1)
    assert consumer.read(4096) == b""


@pytest.mark.parametrize("fmt", ["jsonl", "kiss"])
def test_stalled_reader_gets_every_packet_once(fmt):
    """The consumer stops reading for 3 s while 600 packets (more than the pty's buffer) are queued:
    writes time out, some in the middle of a packet.  Every packet arrives exactly once, whole; each
    partial one is marked so the consumer drops it (newline / FESC before FEND)."""
    n = 600 if fmt == "jsonl" else 20000  # about 90 kB and 120 kB: more than the pty holds
    reader = StalledReader()
    sink = SerialSink(reader.port, fmt=fmt, capacity=n, write_timeout=0.3, backoff_initial=0.05,
                      backoff_max=0.2)
    try:
        for i in range(n):
            sink.publish(_packet(i % 4096))
        time.sleep(3.0)  # stalled: the pty's buffer fills, writes time out, the port is reopened
        assert sink.failures >= 1 and sink.sent < n
        data = reader.drain()
        _wait(lambda: sink.pending == 0)
        data += reader.drain(quiet=0.5)
    finally:
        sink.close(1.0)
        reader.close()
    assert sink.sent == n and sink.dropped == 0 and sink.lost_at_exit == 0
    if fmt == "jsonl":
        got, broken = [], 0
        for line in data.split(b"\n")[:-1]:
            try:
                got.append(json.loads(line)["frame"])
            except ValueError:
                broken += 1  # a partial line, ended by the marker
        assert data.endswith(b"\n")
    else:
        dec = kiss.KissDecoder()
        frames = dec.feed(data)
        got = [int.from_bytes(payload, "big") >> 4 for _, _, payload in frames]
        broken = dec.errors
    assert got == [i % 4096 for i in range(n)]  # in order, none twice, none lost
    assert broken == sink.partial_writes
    print(f"{fmt}: {sink.failures} write timeouts, {sink.partial_writes} in the middle of a packet")


@pytest.mark.parametrize("fmt", ["jsonl", "kiss"])
def test_a_packet_cut_short_is_marked_and_sent_again_whole(fmt):
    """A 200 kB packet cannot fit a stalled pty: the timed-out write leaves part of it on the wire.
    The consumer drops the partial copy (the marker) and receives the packet once, whole, then the next."""
    reader = StalledReader()
    sink = SerialSink(reader.port, fmt=fmt, capacity=4, write_timeout=0.3, backoff_initial=0.05, backoff_max=0.1)
    big_payload = bytes(range(256)) * 800  # 204,800 bytes, FEND and FESC among them
    if fmt == "jsonl":
        big = b'{"blob": "' + b"a" * 200_000 + b'"}\n'
        small = _packet(7).to_json_line().encode()
    else:
        big = kiss.encode(big_payload)
        small = kiss.encode(b"\x07")
    try:
        sink.publish_bytes(big)
        sink.publish_bytes(small)
        _wait(lambda: sink.partial_writes >= 1)  # the first write timed out in the middle of the packet
        time.sleep(1.0)  # more attempts time out meanwhile, taking no byte (the pty is full)
        assert sink.failures >= 2 and sink.sent == 0
        data = reader.drain(quiet=1.0)
        _wait(lambda: sink.pending == 0)
        data += reader.drain(quiet=0.5)
    finally:
        sink.close(1.0)
        reader.close()
    assert sink.sent == 2 and sink.dropped == 0
    if fmt == "jsonl":
        lines = data.split(b"\n")
        assert lines[-1] == b""
        whole = [l + b"\n" for l in lines[:-1] if l.endswith(b'"}') or l == small[:-1]]
        assert whole == [big, small]
        assert len(lines) - 1 == 2 + sink.partial_writes  # each partial copy ended by its own newline
    else:
        dec = kiss.KissDecoder()
        frames = dec.feed(data)
        assert [payload for _, _, payload in frames] == [big_payload, b"\x07"]
        assert dec.errors == sink.partial_writes  # each partial frame fails its escape check: dropped
