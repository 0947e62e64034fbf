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

from daemon_support import NullModem, make_capture, read_exactly, truth_bits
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
        # after a failed write a newline ends any half-written line before the queue is sent
        want = b"\n" + b"".join(lines[3:3 + capacity])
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
        want = b"\n" + b"".join(lines[i] for i in kept)
        assert read_exactly(consumer, len(want)) == want
        _wait(lambda: sink.pending == 0)
        assert sink.sent == 3 + capacity + capacity and sink.dropped == extra
    finally:
        sink.close(1.0)
    assert sink.lost_at_exit == 0
    time.sleep(0.1)
    assert consumer.read(4096) == b""
