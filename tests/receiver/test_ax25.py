"""AX.25 UI frames inside KISS (``--serial-format ax25``), read by direwolf's own ``kissutil``.

* the address field and frame layout byte for byte (AX.25 2.2, sections 3.12 and 6);
* ``occ-rx --replay`` into a real pty, ``kissutil`` (Debian package direwolf) on the other end:
  every packet arrives as ``N0CALL-1>OCCRX:`` with the packet's data bytes as information field,
  while the raw KISS format is what kissutil rejects ("Frame length 6 not in allowable range");
* direwolf itself, headless, takes every frame on its TCP KISS port for transmission;
* bad callsigns are one-line errors.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import subprocess
import time

import pytest

from daemon_support import NullModem, make_capture
from receiver.io import ax25, kiss
from receiver.io.sinks import encode_packet
from receiver.service.cli import main
from receiver.types import Line, Packet
from tools_support import need_program


def test_address_and_frame_layout():
    f = ax25.UiFramer.parse("n0call-1", "OCCRX")
    frame = f.frame(b"\x01\x02")
    # destination OCCRX (space padded), C bit set, SSID 0; source N0CALL-1, last address
    assert frame[:7] == bytes([ord(c) << 1 for c in "OCCRX "]) + bytes([0xE0])
    assert frame[7:14] == bytes([ord(c) << 1 for c in "N0CALL"]) + bytes([0x60 | (1 << 1) | 1])
    assert frame[14:16] == bytes([0x03, 0xF0]) and frame[16:] == b"\x01\x02" and len(frame) == 18
    dest, src, info = ax25.decode_ui(frame)
    assert (str(dest), str(src), info) == ("OCCRX", "N0CALL-1", b"\x01\x02")
    with pytest.raises(ax25.Ax25Error, match="exceeds 256"):
        f.frame(bytes(257))


@pytest.mark.parametrize("bad", ["", "TOOLONGCALL", "N0CALL-16", "N0-CALL", "N0CALL-x"])
def test_bad_callsigns(bad):
    with pytest.raises(ax25.Ax25Error):
        ax25.UiFramer.parse(bad, "OCCRX")


def test_lines_without_data_send_nothing():
    f = ax25.UiFramer.parse("N0CALL", "OCCRX")
    stats = Line("stats", {"frames_in": 3})
    assert encode_packet(stats, "ax25", f) == b"" and encode_packet(stats, "kiss") == b""
    p = Packet(frame=0, row=1, data_bits="1" * 8, data_hex="ff")
    assert kiss.KissDecoder().feed(encode_packet(p, "ax25", f))[0][2] == f.frame(b"\xff")


def _run_cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def test_ax25_needs_a_valid_source_callsign(tmp_path):
    cap = tmp_path / "none"
    code, _, err = _run_cli(["--replay", str(cap), "--serial", "/dev/null", "--serial-format", "ax25"])
    assert code == 2 and "needs ax25-source" in err and "Traceback" not in err
    code, _, err = _run_cli(["--replay", str(cap), "--serial", "/dev/null", "--serial-format", "ax25",
                             "--ax25-source", "BAD-CALL-1"])
    assert code == 2 and "'BAD-CALL-1' is not a callsign" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("ax25") / "cap")


def _kissutil_frames(output: bytes) -> list[tuple[str, str, bytes]]:
    """``[0] SRC>DST:info`` lines of kissutil (control bytes shown as ``<0xNN>``)."""
    frames = []
    for line in output.split(b"\n"):
        m = re.match(rb"^\[0\] ([A-Z0-9-]+)>([A-Z0-9-]+):(.*)$", line)
        if m:
            info = re.sub(rb"<0x([0-9a-f]{2})>", lambda g: bytes.fromhex(g[1].decode()), m[3])
            frames.append((m[1].decode(), m[2].decode(), info))
    return frames


def _through_kissutil(tmp_path, capture, fmt_args) -> tuple[bytes, list[str]]:
    kissutil = need_program("kissutil", "direwolf")
    modem = NullModem(tmp_path)
    proc = subprocess.Popen([kissutil, "-p", modem.port_b, "-s", "115200"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        time.sleep(1.0)  # kissutil opens and configures the port
        code, out, err = _run_cli(["--replay", str(capture), "--serial", modem.port_a, "--stdout",
                                   "--log-level", "warning", *fmt_args])
        assert code == 0, err
        time.sleep(1.5)  # the relay and kissutil catch up
    finally:
        proc.terminate()
        got = proc.communicate(timeout=10)[0]
        modem.close()
    return got, out.splitlines()


def test_kissutil_accepts_every_packet(tmp_path, capture):
    got, lines = _through_kissutil(tmp_path, capture, ["--serial-format", "ax25", "--ax25-source", "N0CALL-1"])
    packets = [json.loads(l) for l in lines]
    assert len(packets) >= 12, "the test capture holds a dozen packets"
    frames = _kissutil_frames(got)
    assert b"not in allowable range" not in got and b"ERROR" not in got, got.decode(errors="replace")
    assert [(s, d) for s, d, _ in frames] == [("N0CALL-1", "OCCRX")] * len(packets)
    assert [info.hex() for _, _, info in frames] == [p["data_hex"] for p in packets]


def test_raw_kiss_is_what_kissutil_rejects(tmp_path, capture):
    """The reason for the ax25 format: raw KISS frames carry no AX.25 header."""
    got, lines = _through_kissutil(tmp_path, capture, ["--serial-format", "kiss"])
    assert _kissutil_frames(got) == []
    rejected = re.findall(rb"Frame length (\d+) not in allowable range of 15 to 2123", got)
    assert len(rejected) == len(lines) > 0
    assert {int(n) for n in rejected} == {len(json.loads(l)["data_hex"]) // 2 for l in lines}  # the data bytes alone


def test_a_line_too_long_for_one_frame_is_counted_not_raised(tmp_path):
    from receiver.io.sinks import SerialSink

    sink = SerialSink(str(tmp_path / "ttyGONE"), fmt="ax25", framer=ax25.UiFramer.parse("N0CALL", "OCCRX"),
                      backoff_initial=0.01, backoff_max=0.02)
    try:
        sink.publish(Line("message", {"data_hex": "00" * 257}))  # 257 bytes > AX.25's 256
        sink.publish(Line("message", {"data_hex": "00" * 256}))
        assert sink.unsendable == 1 and sink.pending == 1
    finally:
        sink.close(timeout=0.1)


def _free_port_below_49152(rng) -> int:
    """A free TCP port that direwolf takes (it refuses the ephemeral range as a KISSPORT)."""
    import socket

    for _ in range(200):
        port = rng.randrange(20000, 49152)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
                return port
            except OSError:
                continue
    raise RuntimeError("no free port in 20000-49151")


def test_direwolf_takes_every_frame_for_transmission(tmp_path, capture):
    """direwolf itself (headless: audio in from an idle pipe, audio out to null) as the TNC at
    the other end: occ-rx writes to its TCP KISS port through pyserial's socket:// URL, and
    direwolf queues every packet for transmission on channel 0 ("[0L] N0CALL-1>OCCRX:..."),
    where it rejects raw KISS frames."""
    import random
    import socket

    direwolf = need_program("direwolf", "direwolf")
    port = _free_port_below_49152(random.Random())
    (tmp_path / "dw.conf").write_text("ADEVICE stdin null\nACHANNELS 1\nCHANNEL 0\nMYCALL N0CALL-1\n"
                                      f"MODEM 1200\nKISSPORT {port}\nAGWPORT 0\n")
    proc = subprocess.Popen([direwolf, "-c", "dw.conf", "-t", "0", "-"], cwd=tmp_path, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        for _ in range(100):  # until its KISS port listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        else:
            pytest.fail(f"direwolf did not listen on {port}")
        url = f"socket://127.0.0.1:{port}"
        code, out, err = _run_cli(["--replay", str(capture), "--serial", url, "--serial-format", "ax25",
                                   "--ax25-source", "N0CALL-1", "--stdout", "--log-level", "warning"])
        assert code == 0, err
        code, out_raw, err = _run_cli(["--replay", str(capture), "--serial", url, "--serial-format", "kiss",
                                       "--stdout", "--log-level", "warning"])
        assert code == 0, err
        time.sleep(1.0)
    finally:
        proc.terminate()
        got = proc.communicate(timeout=10)[0]
    packets = [json.loads(l) for l in out.splitlines()]
    assert len(packets) >= 12
    sent = []
    for line in got.split(b"\n"):
        m = re.match(rb"^\[0L\] N0CALL-1>OCCRX:(.*)$", line)
        if m:
            sent.append(re.sub(rb"<0x([0-9a-f]{2})>", lambda g: bytes.fromhex(g[1].decode()), m[1]).hex())
    assert sent == [p["data_hex"] for p in packets], got.decode(errors="replace")[-2000:]
    assert got.count(b"not in allowable range of 15 to 2123") == len(out_raw.splitlines())
