"""The example consumers of docs/examples/ against real output of occ-rx.

* ``occ_consumer.py`` reads a real pty (the daemon's serial output through a null modem):
  every packet printed, a message printed, stats/unknown classes and a broken line skipped and
  counted; and standard input;
* the MicroPython consumer's parser (``micropython/occ_uart.py``, run here under CPython: no
  MicroPython interpreter is packaged for Debian) on the bytes a pyserial reader got from a pty.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from daemon_support import NullModem, make_capture, read_exactly
from receiver.io.sinks import SerialSink
from receiver.service.cli import main
from receiver.types import Line, utc_time, with_time

ROOT = Path(__file__).resolve().parents[2]
CONSUMER = ROOT / "docs" / "examples" / "occ_consumer.py"
UART = ROOT / "docs" / "examples" / "micropython" / "occ_uart.py"


class _Message:
    def to_dict(self):
        return {"class": "message", "id": 3, "bytes": 5, "data_hex": "68656c6c6f", "text": "hello"}

    def to_json_line(self):
        return json.dumps(self.to_dict()) + "\n"


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("examples") / "cap")


@pytest.fixture(scope="module")
def reference(capture):
    """The packet lines occ-rx prints for the capture."""
    proc = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(capture),
                           "--log-level", "warning"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(l) for l in proc.stdout.splitlines()]
    assert len(lines) >= 12
    return lines


def _extra_lines(port: str) -> None:
    """A message, a line of an unknown class and half a line, written by a real serial sink."""
    sink = SerialSink(port)
    sink.publish(with_time(_Message(), utc_time()))
    sink.publish(Line("weather", {"rain_mm": 0}))
    sink.publish_bytes(b'{"class": "packet", "frame": 9, "ro\n')  # cut short, as after a reconnect
    sink.close(5.0)
    assert sink.sent == 3


def test_python_consumer_on_a_pty(tmp_path, capture, reference):
    modem = NullModem(tmp_path)
    # SIGINT at its default even when this run was started in the background (which ignores SIGINT, and a
    # child inherits that): the consumer is stopped with it below
    proc = subprocess.Popen([sys.executable, str(CONSUMER), modem.port_b, "--stats"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        time.sleep(0.5)
        assert main(["--replay", str(capture), "--serial", modem.port_a, "--stats-lines",
                     "--log-level", "warning"]) == 0
        _extra_lines(modem.port_a)
        time.sleep(1.5)  # the consumer reads every 0.5 s at most
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
        modem.close()
    assert proc.returncode == 0, err
    printed = out.splitlines()
    packets = [l for l in printed if l.startswith("packet ")]
    assert [l.rsplit(": ", 1)[1] for l in packets] == [d["data_hex"] for d in reference]
    assert all(f"frame {d['frame']} row {d['row']}:" in l for l, d in zip(packets, reference))
    messages = [l for l in printed if l.startswith("message ")]
    assert len(messages) == 1 and "id 3 (5 bytes): 'hello'" in messages[0]
    assert sum(l.startswith("stats ") for l in printed) == 1 and len(printed) == len(reference) + 2
    assert (f"{len(reference)} packets, 1 messages, 1 stats lines, 1 lines of other classes skipped, "
            "1 bad lines skipped") in err


def test_python_consumer_on_stdin(capture, reference):
    rx = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(capture), "--stats-lines",
                         "--log-level", "warning"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    proc = subprocess.run([sys.executable, str(CONSUMER), "-"], input=rx.stdout, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0
    assert len(proc.stdout.splitlines()) == len(reference)  # stats lines not shown without --stats
    assert f"{len(reference)} packets, 0 messages, 1 stats lines" in proc.stderr


def _uart_module():
    spec = importlib.util.spec_from_file_location("occ_uart", UART)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)  # machine is imported only by run(), on the board
    return mod


def test_micropython_parser_on_bytes_from_a_pty(tmp_path, capture, reference):
    uart = _uart_module()
    modem = NullModem(tmp_path)
    port = serial.Serial(modem.port_b, 115200, timeout=0.2)
    try:
        assert main(["--replay", str(capture), "--serial", modem.port_a, "--stats-lines",
                     "--log-level", "warning"]) == 0
        _extra_lines(modem.port_a)
        data = read_exactly(port, 1 << 20, timeout=2.0)
    finally:
        port.close()
        modem.close()
    data += b"x" * (uart.MAX_LINE + 10) + b"\n"  # a line longer than the bound
    reader = uart.LineReader()
    kinds, got = [], []
    for i in range(0, len(data), 37):  # as a UART delivers it, in pieces
        for raw in reader.feed(data[i:i + 37]):
            kind, line = uart.parse(raw)
            kinds.append(kind)
            if line is not None:
                got.append(line)
    assert [d["data_hex"] for d in got if d["class"] == "packet"] == [d["data_hex"] for d in reference]
    assert [d.get("text") for d in got if d["class"] == "message"] == ["hello"]
    assert kinds.count("skip") == 2 and kinds.count("bad") == 1 and reader.dropped == 1
