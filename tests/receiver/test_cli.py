"""The occ-rx command line: help, config files, replay output and summary, bad frames, recording."""

from __future__ import annotations

import contextlib
import io
import json
import logging
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from daemon_support import make_capture, truth_bits
from receiver.service import cli, config
from receiver.service.cli import main
from receiver.service.config import OPTIONS, ConfigError, load_settings, read_config_file


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("cli") / "cap")


def run(argv) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    return code, out.getvalue()


def key(line: str) -> tuple:
    d = json.loads(line)
    return d["frame"], d["row"], d["data_bits"]


def untimed(line: str) -> dict:
    """A line without its wall-clock ``time`` (which differs from run to run)."""
    d = json.loads(line)
    assert d.pop("time").endswith("Z")
    return d


@pytest.fixture(scope="module")
def reference(capture):
    code, out = run(["--replay", str(capture), "--log-level", "warning"])
    assert code == 0
    return out.splitlines(keepends=True)


def test_version_and_help():
    r = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip().startswith("occ-rx 0.")
    r = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    for word in ("--replay DIR", "--camera", "--serial PORT", "--serial-format", "--record DIR",
                 "--config PATH", "examples:", "subcommands:", "docs/daemon.md"):
        assert word in r.stdout, word
    assert "(issue" not in r.stdout  # no project-internal references in the user's help


def test_replay_prints_spec_lines_and_a_summary(capture, reference, capsys):
    assert len(reference) >= 12
    truth = set(truth_bits(capture))
    for line in reference:
        d = json.loads(line)
        assert {"frame", "row", "data_bits", "data_hex", "timestamp_ns", "score"} <= d.keys()
        assert line.endswith("\n")
    assert len({(json.loads(l)["frame"], json.loads(l)["data_bits"]) for l in reference} & truth) >= len(truth) - 2
    code, _ = run(["--replay", str(capture), "--log-level", "warning"])
    err = capsys.readouterr().err
    assert code == 0
    assert "frames: 4 decoded of 4 read, no bad frames" in err
    assert f"packets: {len(reference)} published" in err and "rejected" in err
    assert "time per frame:" in err


def test_corrupt_frame_is_reported_and_skipped(capture, reference, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(capture, bad)
    (bad / "frame_000001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    code, out = run(["--replay", str(bad)])
    err = capsys.readouterr().err
    assert code == 0
    assert "frame_000001.png" in err and "1 bad frames skipped" in err
    assert [key(l) for l in out.splitlines()] == [key(l) for l in reference if json.loads(l)["frame"] != 1]


def test_missing_capture_is_a_clear_error(tmp_path, capsys):
    code, out = run(["--replay", str(tmp_path / "nothing")])
    assert code == 2 and out == ""
    assert "nothing" in capsys.readouterr().err


def test_record_then_replay_gives_the_same_packets(capture, reference, tmp_path):
    rec = tmp_path / "rec"
    code, out = run(["--replay", str(capture), "--record", str(rec), "--record-columns", "32",
                     "--log-level", "warning"])
    assert code == 0 and [untimed(l) for l in out.splitlines()] == [untimed(l) for l in reference]
    meta = json.loads((rec / "capture.json").read_text())
    src = json.loads((capture / "capture.json").read_text())
    assert meta["width"] == 32 and meta["height"] == src["height"]
    assert src["crop_x"] <= meta["crop_x"] <= src["crop_x"] + src["width"] - 32
    assert len(meta["frames"]) == 4 and meta["timestamps_ns"] == src["timestamps_ns"]
    assert meta["framing"] == src["framing"] and meta["exposure_us"] == src["exposure_us"]
    code, again = run(["--replay", str(rec), "--log-level", "warning"])
    assert code == 0
    assert [key(l) for l in again.splitlines()] == [key(l) for l in reference]


def test_every_option_is_a_config_key(tmp_path):
    lines = []
    for o in OPTIONS:
        if o.default is not None:
            v = o.default
            lines.append(f"{o.name} = " + (json.dumps(v) if not isinstance(v, bool) else str(v).lower()))
    path = tmp_path / "all.toml"
    path.write_text("\n".join(lines) + "\n")
    values = read_config_file(path)
    assert set(values) == {o.key for o in OPTIONS if o.default is not None}


def test_precedence_default_file_command_line(tmp_path):
    path = tmp_path / "occ-rx.toml"
    path.write_text('serial = "/dev/ttyAMA0"\nserial-format = "kiss"\nthreads = 2\nexposure_us = 312\n')
    s, used = load_settings({"threads": 3}, path)
    assert used == path
    assert (s.serial, s.serial_format, s.threads, s.exposure_us) == ("/dev/ttyAMA0", "kiss", 3, 312.0)
    assert s.baud == 115200 and s.stdout is False  # a serial port turns stdout off unless asked


@pytest.mark.parametrize("text, message", [
    ("serial_speed = 9600\n", "unknown key 'serial_speed'"),
    ('threads = "two"\n', "threads must be int"),
    ('serial-format = "xml"\n', "serial-format must be one of jsonl, kiss"),
    ("threads = \n", "not valid TOML"),
])
def test_bad_config_names_file_and_problem(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        read_config_file(path)
    assert str(path) in str(e.value) and message in str(e.value)


def test_bad_config_exits_2(tmp_path, capsys):
    assert main(["--config", str(tmp_path / "none.toml")]) == 2
    assert "config file not found" in capsys.readouterr().err


def test_service_default_config_path(tmp_path, monkeypatch):
    path = tmp_path / "occ-rx.toml"
    path.write_text('equalizer = "none"\n')
    monkeypatch.setattr(config, "DEFAULT_CONFIG_PATH", path)
    assert config.default_config_path({}) is None  # interactive: no implicit config
    assert config.default_config_path({"INVOCATION_ID": "1"}) == path  # under systemd
    s, used = load_settings({}, None, env={"NOTIFY_SOCKET": "/run/x"})
    assert used == path and s.equalizer == "none"


def test_journal_log_format():
    buf = io.StringIO()
    cli.setup_logging("info", journal=True, stream=buf)
    logging.getLogger("occ-rx.test").warning("camera lost")
    logging.getLogger("occ-rx.test").info("two\nlines")
    assert buf.getvalue() == "<4>occ-rx.test: camera lost\n<6>occ-rx.test: two\n<6>lines\n"
    cli.setup_logging("info", journal=False, stream=buf)


def test_subcommands_dispatch(monkeypatch, capsys, tmp_path):
    mod = tmp_path / "occ_rx_test_tool.py"
    mod.write_text("def main(argv):\n    print('tool', argv)\n    return 3\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(cli.SUBCOMMANDS, "tool", ("occ_rx_test_tool:main", "a test tool"))
    monkeypatch.setitem(cli.SUBCOMMANDS, "gone", ("occ_rx_no_such_module:main", "missing"))
    assert main(["tool", "--x", "1"]) == 3
    assert "tool ['--x', '1']" in capsys.readouterr().out
    assert main(["gone"]) == 2
    assert "not available" in capsys.readouterr().err


def test_example_config_is_valid():
    values = read_config_file(Path(__file__).resolve().parents[2] / "systemd" / "occ-rx.toml")
    assert values["camera"] == "picamera2" and values["serial_format"] == "jsonl"


def test_recordings_are_never_overwritten(capture, tmp_path, capsys):
    from receiver.service.daemon import recording_directory

    rec = tmp_path / "rec"
    for _ in range(2):
        assert run(["--replay", str(capture), "--record", str(rec), "--log-level", "warning"])[0] == 0
    assert (rec / "capture.json").exists() and (tmp_path / "rec-1" / "capture.json").exists()
    assert recording_directory(str(tmp_path / "r-%Y")).name == "r-" + __import__("time").strftime("%Y")
    assert run(["--replay", str(capture), "--record", str(capture)])[0] == 2
    assert "cannot record into the capture being replayed" in capsys.readouterr().err


def test_bad_model_exits_2_and_signal_handlers_are_restored(capture, tmp_path, capsys):
    import signal

    before = signal.getsignal(signal.SIGINT)
    (tmp_path / "model.onnx").write_bytes(b"not an onnx model")
    assert run(["--replay", str(capture), "--model", str(tmp_path / "model.onnx")])[0] == 2
    err = capsys.readouterr().err
    assert "cannot build the decoder" in err and "model.onnx" in err
    assert signal.getsignal(signal.SIGINT) is before


def test_a_stop_signal_while_starting_exits_0(monkeypatch, capsys, tmp_path):
    """SIGTERM before the daemon runs (while the settings are read): exit 0 at once, no traceback,
    and the caller's signal handlers are back afterwards."""
    import os
    import signal

    before = signal.getsignal(signal.SIGTERM)
    real = cli.load_settings

    def load_then_signal(*a, **kw):
        os.kill(os.getpid(), signal.SIGTERM)
        return real(*a, **kw)

    monkeypatch.setattr(cli, "load_settings", load_then_signal)
    assert main(["--replay", str(tmp_path / "never-read")]) == 0
    err = capsys.readouterr().err
    assert "stopped by SIGTERM while starting" in err and "Traceback" not in err
    assert signal.getsignal(signal.SIGTERM) is before
