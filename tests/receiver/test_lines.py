"""Line classes and wall-clock times (docs/spec.md section 3, issue 14 item 5).

* every packet line says ``"class": "packet"``; the daemon stamps a wall-clock ``time`` (ISO 8601
  UTC with milliseconds, as gpsd writes it), one per frame;
* other lines (a ``Line``: stats, messages) carry another class; packet readers skip them;
* ``--stats-lines`` adds one stats line at the end of a run (and every ``--stats-interval``),
  with the run's exact counts.
"""

from __future__ import annotations

import contextlib
import io
import json
from datetime import datetime, timezone

import pytest

from daemon_support import make_capture, truth_bits
from receiver.service.cli import main
from receiver.service.config import resolve
from receiver.service.daemon import Daemon
from receiver.tools.scoring import packet_lines, read_jsonl
from receiver.types import Line, Packet, utc_time
from test_daemon import SlowDecoder, tiny_capture


def test_utc_time_is_iso8601_utc_with_milliseconds():
    assert utc_time(0) == "1970-01-01T00:00:00.000Z"
    assert utc_time(1797432413.2345) == "2026-12-16T14:46:53.234Z"
    t = utc_time()
    assert abs(datetime.strptime(t, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc).timestamp()
               - datetime.now(timezone.utc).timestamp()) < 5


def test_packet_and_other_lines():
    p = Packet(frame=2, row=7, data_bits="1010", data_hex="a0")
    d = p.to_dict()
    assert list(d)[:3] == ["class", "frame", "row"] and d["class"] == "packet" and "time" not in d
    stamped = json.loads(Packet(frame=2, row=7, data_bits="1010", data_hex="a0", time=utc_time(0)).to_json_line())
    assert list(stamped)[:2] == ["class", "time"] and stamped["time"] == "1970-01-01T00:00:00.000Z"
    s = Line("stats", {"frames_in": 3}, time=utc_time(0))
    assert s.to_json_line() == '{"class": "stats", "time": "1970-01-01T00:00:00.000Z", "frames_in": 3}\n'
    with pytest.raises(ValueError, match="a packet line is a Packet"):
        Line("packet", {})
    with pytest.raises(ValueError, match="'class' or 'time'"):
        Line("stats", {"time": 1})


def test_packet_readers_skip_other_classes(tmp_path):
    text = (Packet(frame=0, row=1, data_bits="1", data_hex="80").to_json_line()
            + Line("stats", {"packets": 1}).to_json_line()
            + '{"class": "message", "seq": 4, "data_hex": "41"}\n'
            + '{"frame": 1, "row": 2, "data_bits": "0"}\n'  # a line of an older receiver: a packet
            + "\n")
    (tmp_path / "out.jsonl").write_text(text)
    got = read_jsonl(tmp_path / "out.jsonl")
    assert [d["frame"] for d in got] == [0, 1] and packet_lines(text) == got
    with pytest.raises(ValueError, match="out.jsonl:2: not a JSON line"):
        (tmp_path / "out.jsonl").write_text(text.replace('{"class": "stats"', "{oops"))
        read_jsonl(tmp_path / "out.jsonl")


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("lines") / "cap")


def _run(argv) -> tuple[int, list[dict]]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    return code, [json.loads(l) for l in out.getvalue().splitlines()]


def test_replay_lines_have_class_and_time_and_one_final_stats_line(capture):
    code, lines = _run(["--replay", str(capture), "--stats-lines", "--log-level", "warning"])
    assert code == 0
    packets = [d for d in lines if d["class"] == "packet"]
    assert lines[-1]["class"] == "stats" and len(lines) == len(packets) + 1
    assert len({(d["frame"], d["data_bits"]) for d in packets} & set(truth_bits(capture))) >= 12
    for d in lines:
        datetime.strptime(d["time"], "%Y-%m-%dT%H:%M:%S.%fZ")
    assert [d["time"] for d in lines] == sorted(d["time"] for d in lines)  # in publishing order
    # the lines of one frame share its time
    by_frame = {}
    for d in packets:
        by_frame.setdefault(d["frame"], set()).add(d["time"])
    assert all(len(t) == 1 for t in by_frame.values())
    st = lines[-1]
    assert st["packets"] == len(packets) and st["frames_in"] == st["frames_decoded"] == 4
    assert st["frames_dropped"] == 0 and st["uptime_s"] > 0
    assert st["sinks"] == {"stdout": {"written": len(packets)}}
    code, plain = _run(["--replay", str(capture), "--log-level", "warning"])
    assert code == 0 and {d["class"] for d in plain} == {"packet"} and len(plain) == len(packets)


def test_periodic_stats_lines(tmp_path):
    """A paced replay of 24 frames at 12 fps (2 s) with stats every 0.5 s: about four periodic
    stats lines and a final one; counts only grow, and the last holds every packet."""
    cap = tiny_capture(tmp_path / "c", 24, fps=12.0)
    s = resolve({"replay": str(cap), "pace": True, "stats_interval": 0.5, "stats_lines": True})
    out = io.StringIO()
    d = Daemon(s, decoder_factory=lambda scene, st: SlowDecoder(), stdout=out)
    assert d.run() == 0
    lines = [json.loads(l) for l in out.getvalue().splitlines()]
    stats = [x for x in lines if x["class"] == "stats"]
    assert 3 <= len(stats) <= 6, len(stats)
    assert [x["packets"] for x in stats] == sorted(x["packets"] for x in stats)
    assert stats[-1]["packets"] == 24 == sum(x["class"] == "packet" for x in lines)
    assert lines[-1]["class"] == "stats"


class _Message:
    """A line of another module (the message layer's shape: class, data_hex, no time field)."""

    def to_dict(self) -> dict:
        return {"class": "message", "id": 7, "data_hex": "4869", "text": "Hi"}

    def to_json_line(self) -> str:
        return json.dumps(self.to_dict()) + "\n"


def test_any_line_gets_the_wall_clock_time_once():
    from receiver.io import kiss
    from receiver.io.sinks import encode_packet
    from receiver.types import with_time

    t = utc_time(0)
    m = with_time(_Message(), t)
    assert list(m.to_dict()) == ["class", "time", "id", "data_hex", "text"] and m.to_dict()["time"] == t
    assert json.loads(m.to_json_line()) == m.to_dict() and m.to_json_line().endswith("}\n")
    assert kiss.KissDecoder().feed(encode_packet(m, "kiss"))[0][2] == b"Hi"
    p = with_time(Packet(frame=0, row=1, data_bits="1", data_hex="80"), t)
    assert isinstance(p, Packet) and p.time == t
    assert with_time(p, utc_time(5)) is p  # a line keeps the time it has
    out = io.StringIO()
    d = Daemon(resolve({"replay": "unused"}), stdout=out)
    d.outputs.publish(_Message())
    d.outputs.close(1.0)
    line = json.loads(out.getvalue())
    assert line["class"] == "message" and line["time"].endswith("Z") and line["text"] == "Hi"
