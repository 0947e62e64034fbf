"""The bad-input matrix (issue 16, item 6): every row is refused at start with exit status 2 and
exactly one log line, which names what was wrong; never a traceback.

Rows cover options (ranges, nan and inf), config files (not UTF-8, a FIFO), capture.json
(absurd values, a FIFO, a symlink to /dev/zero), a model the equalizer cannot run, and
recording directories (not empty, read-only, full).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
from pathlib import Path

import pytest

from daemon_support import tiny_capture
from receiver.service.cli import main

MODELS = Path(__file__).resolve().parents[2] / "models"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return tiny_capture(tmp_path_factory.mktemp("bad") / "cap", 3, fps=30.0)


def _edited_capture(tmp_path: Path, tiny: Path, **changes) -> Path:
    d = tmp_path / "edited"
    d.mkdir()
    meta = json.loads((tiny / "capture.json").read_text())
    for name in meta["frames"]:
        (d / name).write_bytes((tiny / name).read_bytes())
    meta.update(changes)
    (d / "capture.json").write_text(json.dumps(meta))
    return d


def _special_capture_json(tmp_path: Path, tiny: Path, kind: str) -> Path:
    d = _edited_capture(tmp_path, tiny)
    (d / "capture.json").unlink()
    if kind == "fifo":
        os.mkfifo(d / "capture.json")
    else:
        os.symlink("/dev/zero", d / "capture.json")
    return d


def _config(tmp_path: Path, data: bytes | None = None, fifo: bool = False) -> Path:
    p = tmp_path / "occ-rx.toml"
    if fifo:
        os.mkfifo(p)
    else:
        p.write_bytes(data or b"")
    return p


@contextlib.contextmanager
def _tmpfs(path: Path, options: str):
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


@contextlib.contextmanager
def _full_tmpfs(path: Path):
    with _tmpfs(path, "size=1m") as p:
        with open(p / "filler", "wb") as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:  # ENOSPC: full
                pass
        yield p


# (id, argv builder(tmp_path, tiny) -> (argv, context manager or None), expected text of the one error line)
ROWS = [
    ("flush-timeout inf", lambda t, c: ["--replay", str(c), "--flush-timeout", "inf"],
     "command line: flush-timeout must be a finite number from 0 to 3600, got inf"),
    ("threads 100000", lambda t, c: ["--replay", str(c), "--threads", "100000"],
     "command line: threads must be from 1 to 64, got 100000"),
    ("data-bits 1e9", lambda t, c: ["--replay", str(c), "--data-bits", "1000000000"],
     "command line: data-bits must be from 1 to 1024, got 1000000000"),
    ("sync-threshold nan", lambda t, c: ["--replay", str(c), "--sync-threshold", "nan"],
     "command line: sync-threshold must be a finite number from 0 to 1, got nan"),
    ("min-bit-margin 2", lambda t, c: ["--replay", str(c), "--min-bit-margin", "2"],
     "command line: min-bit-margin must be from 0 to 1, got 2.0"),
    ("fps 1e-300", lambda t, c: ["--fps", "1e-300"], "command line: fps must be from 0.1 to 1000, got 1e-300"),
    ("record-columns 8", lambda t, c: ["--replay", str(c), "--record", str(t / "r"), "--record-columns", "8"],
     "command line: record-columns must be 0 (whole frames) or 16 to 65535 (the decoder needs a 16-column ROI), "
     "got 8"),
    ("serial-queue 0", lambda t, c: ["--replay", str(c), "--serial-queue", "0"],
     "command line: serial-queue must be from 1 to 1e+06, got 0"),
    ("frame-queue 0", lambda t, c: ["--replay", str(c), "--frame-queue", "0"],
     "command line: frame-queue must be from 1 to 1024, got 0"),
    ("stats-interval -1", lambda t, c: ["--replay", str(c), "--stats-interval", "-1"],
     "command line: stats-interval must be from 0 to 86400, got -1.0"),
    ("stall-timeout 0", lambda t, c: ["--replay", str(c), "--stall-timeout", "0"],
     "command line: stall-timeout must be from 1 to 3600, got 0.0"),
    ("baud 0", lambda t, c: ["--replay", str(c), "--baud", "0"], "command line: baud must be from 50 to 4e+06, got 0"),
    ("exposure -5", lambda t, c: ["--replay", str(c), "--exposure-us", "-5"],
     "command line: exposure-us must be from 1 to 1e+06, got -5.0"),
    ("gamma nan", lambda t, c: ["--replay", str(c), "--gamma", "nan"],
     "command line: gamma must be srgb, linear or a positive number, got 'nan'"),
    ("header 11a1", lambda t, c: ["--replay", str(c), "--header", "11a1"],
     "command line: header must be 1 to 64 characters 0 and 1, got '11a1'"),
    ("mlp model, cae equalizer", lambda t, c: ["--replay", str(c), "--equalizer", "cae", "--model",
                                               str(MODELS / "mlp_444us.onnx")],
     "mlp_444us.onnx: a mlp model, which the 'cae' equalizer cannot run (it needs a "),
    ("model with equalizer none", lambda t, c: ["--replay", str(c), "--equalizer", "none", "--model",
                                                str(MODELS / "mlp_444us.onnx")],
     "the 'none' equalizer uses no model"),
    ("config not UTF-8", lambda t, c: ["--config", str(_config(t, b'replay = "\xff\xfe"\n'))],
     "occ-rx.toml: not UTF-8 text (byte 10); TOML files must be UTF-8"),
    ("config FIFO", lambda t, c: ["--config", str(_config(t, fifo=True))],
     "occ-rx.toml: the config file is not a regular file"),
    ("config threads", lambda t, c: ["--config", str(_config(t, b"threads = 100000\n"))],
     "occ-rx.toml: threads must be from 1 to 64, got 100000"),
    ("config flush-timeout inf", lambda t, c: ["--config", str(_config(t, b"flush-timeout = inf\n"))],
     "occ-rx.toml: flush-timeout must be a finite number from 0 to 3600, got inf"),
    ("capture.json fps 1e-300", lambda t, c: ["--replay", str(_edited_capture(t, c, fps=1e-300))],
     "capture.json: 'fps' must be from 0.01 to 10000, got 1e-300"),
    ("capture.json width 1e9", lambda t, c: ["--replay", str(_edited_capture(t, c, width=10**9))],
     "capture.json: 'width' must be at most 16384 pixels, got 1000000000"),
    ("capture.json data bits 1e9", lambda t, c: ["--replay", str(_edited_capture(
        t, c, framing={"header": "11111", "data_bits": 10**9, "stuff_every": 3, "trailer": "0"}))],
     "capture.json: invalid 'framing': at most 1024 data bits"),
    ("capture.json black level", lambda t, c: ["--replay", str(_edited_capture(t, c, black_level=300))],
     "capture.json: 'black_level' 300 is not below the full scale 2**bit_depth = 256"),
    ("capture.json timestamps", lambda t, c: ["--replay", str(_edited_capture(t, c, timestamps_ns=[0, -1, 2]))],
     "capture.json: 'timestamps_ns' must be a list of integers from 0 to 2**63 - 1"),
    ("capture.json FIFO", lambda t, c: ["--replay", str(_special_capture_json(t, c, "fifo"))],
     "capture.json: not a regular file (a FIFO, device or directory is never read)"),
    ("capture.json -> /dev/zero", lambda t, c: ["--replay", str(_special_capture_json(t, c, "zero"))],
     "resolves to /dev/zero, outside the capture directory"),
    ("replay missing", lambda t, c: ["--replay", str(t / "nowhere")], "nowhere: capture directory not found"),
    ("record into the replay", lambda t, c: ["--replay", str(c), "--record", str(c)],
     "cannot record into the capture being replayed"),
    ("record not empty", lambda t, c: ["--replay", str(c), "--record", str(_config(t, b"x").parent)],
     "the directory is not empty (files there could be overwritten); choose an empty or new directory, or pass "
     "--record-force"),
    ("record read-only", lambda t, c: (["--replay", str(c), "--record", str(t / "ro")], _tmpfs(t / "ro", "size=1m,ro")),
     "ro: cannot write there: Read-only file system"),
    ("record full disk", lambda t, c: (["--replay", str(c), "--record", str(t / "full" / "rec")], _full_tmpfs(t / "full")),
     "rec: cannot write there: No space left on device"),
]


@pytest.mark.parametrize("build, expected", [r[1:] for r in ROWS], ids=[r[0] for r in ROWS])
def test_bad_input_is_one_line_and_exit_2(tmp_path, tiny, capsys, build, expected):
    built = build(tmp_path, tiny)
    argv, cm = built if isinstance(built, tuple) else (built, None)
    with contextlib.ExitStack() as stack:
        if cm is not None:
            stack.enter_context(cm)
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            code = main([*argv, "--log-level", "warning"])
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert "ERROR" in lines[0] and expected in lines[0], lines[0]
    assert out.getvalue() == ""
