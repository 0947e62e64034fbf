"""Settings of ``occ-rx``: one table of options serves the command line and the TOML file.

Every long option ``--some-thing`` is also a TOML key ``some-thing`` (``some_thing`` is
accepted too).  Precedence: built-in default < config file < command line.  The config
file is ``--config PATH``; when the process runs under systemd without ``--config``, the
default ``/etc/occ-rx/occ-rx.toml`` is read if it exists.
"""

from __future__ import annotations

import argparse
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_CONFIG_PATH = Path("/etc/occ-rx/occ-rx.toml")


class ConfigError(ValueError):
    """A bad setting; the message names the file or option and the problem."""


@dataclass(frozen=True)
class Option:
    name: str  # long option without dashes, e.g. "serial-format"
    type: type  # str, int, float, bool
    default: Any
    help: str
    group: str
    choices: tuple | None = None
    metavar: str | None = None
    cli_only: bool = False

    @property
    def key(self) -> str:
        return self.name.replace("-", "_")


SOURCE, LINK, DECODE, OUTPUT, RECORD, DAEMON = (
    "frame source", "link and framing (override capture.json or set the live camera's)",
    "decoding", "output", "recording", "daemon")

OPTIONS: tuple[Option, ...] = (
    Option("replay", str, None, "replay a capture directory instead of a live camera", SOURCE, metavar="DIR"),
    Option("pace", bool, False, "replay at the capture's frame rate, as a live camera would", SOURCE),
    Option("camera", str, "picamera2", "live camera backend: picamera2 (Pi CSI camera, libcamera) or v4l2 "
           "(USB camera)", SOURCE, choices=("picamera2", "v4l2")),
    Option("device", str, "/dev/video0", "V4L2 device (v4l2 backend)", SOURCE, metavar="DEV"),
    Option("camera-num", int, 0, "camera index (picamera2 backend)", SOURCE, metavar="N"),
    Option("fourcc", str, "MJPG", "V4L2 pixel format (v4l2 backend)", SOURCE),
    Option("width", int, 1920, "live frame width in pixels", SOURCE, metavar="PX"),
    Option("height", int, 1080, "live frame height in pixels", SOURCE, metavar="PX"),
    Option("fps", float, 30.0, "live frame rate", SOURCE),
    Option("gain", float, 1.0, "analogue gain (picamera2 backend)", SOURCE),
    Option("picamera2-stream", str, "main", "picamera2 stream to decode: main (processed, ISP set for clean "
           "bands) or raw (the sensor's Bayer data, green sites, linear); docs/pi.md", SOURCE, choices=("main", "raw")),
    Option("raw-format", str, None, "raw stream format, e.g. SRGGB10_CSI2P (default: the sensor mode's)", SOURCE,
           metavar="FMT"),
    Option("gamma", str, None, "camera transfer function: srgb, linear or a power g "
           "(live default srgb; replay: capture.json)", SOURCE),
    Option("channel", str, None, "colour plane carrying the signal (live default green)", SOURCE,
           choices=("red", "green", "blue", "gray")),
    Option("black-level", float, None, "black level in pixel units (live default 0)", SOURCE, metavar="DN"),
    Option("exposure-us", float, None, "exposure in microseconds (live: requested, default 444; replay: "
           "overrides the declared one)", LINK, metavar="US"),
    Option("row-period-us", float, None, "row period Ts in microseconds (default 18.904)", LINK, metavar="US"),
    Option("symbol-us", float, None, "Manchester chip time in microseconds (default 94.5)", LINK, metavar="US"),
    Option("header", str, None, "packet header bits (default 11111)", LINK, metavar="BITS"),
    Option("data-bits", int, None, "data bits per packet (default 42)", LINK, metavar="N"),
    Option("stuff-every", int, None, "a stuffed bit after every N data bits (default 3)", LINK, metavar="N"),
    Option("trailer", str, None, "packet trailer bits (default 0)", LINK, metavar="BITS"),
    Option("equalizer", str, "cae", "equalizer: cae (the convolutional autoencoder), none (plain "
           "threshold) or any other the receiver offers", DECODE, metavar="NAME"),
    Option("model", str, None, "ONNX model file (default: the shipped model nearest the scene's ESR)",
           DECODE, metavar="PATH"),
    Option("threads", int, 1, "onnxruntime threads", DECODE, metavar="N"),
    Option("sync-threshold", float, 0.5, "Pearson correlation with the trailer+header template that makes a "
           "sync candidate", DECODE, metavar="R"),
    Option("min-bit-margin", float, 0.05, "publish a packet only if its weakest payload bit's chip difference "
           "(0..1 scale) is at least this; together with the header, stuffed-bit and trailer checks",
           DECODE, metavar="M"),
    Option("max-violations", int, 0, "header, stuffed-bit and trailer checks a published packet may fail",
           DECODE, metavar="N"),
    Option("calibrate-every", int, 0, "measure the true exposure and chip time from every N-th frame and "
           "decode with the tracked estimate (0: off, trust the declared figures)", DECODE, metavar="N"),
    Option("serial", str, None, "publish packets on this serial port (e.g. /dev/ttyAMA0, /dev/ttyUSB0)",
           OUTPUT, metavar="PORT"),
    Option("baud", int, 115200, "serial line speed", OUTPUT),
    Option("serial-format", str, "jsonl", "jsonl: the JSON lines of standard output; kiss: KISS data "
           "frames carrying the packet's data bytes", OUTPUT, choices=("jsonl", "kiss")),
    Option("serial-queue", int, 1024, "packets that may wait while the port is gone; beyond, the oldest "
           "are dropped and counted", OUTPUT, metavar="N"),
    Option("serial-write-timeout", float, 2.0, "seconds a serial write may take", OUTPUT, metavar="S"),
    Option("stdout", bool, None, "also write JSON lines to standard output (default: only when no "
           "serial port is set)", OUTPUT),
    Option("record", str, None, "record the frames as a capture directory (replayable)", RECORD, metavar="DIR"),
    Option("record-columns", int, 64, "columns kept around the source when recording (0 = whole frame)",
           RECORD, metavar="N"),
    Option("record-format", str, "png", "frame files of the recording", RECORD, choices=("png", "npy")),
    Option("frame-queue", int, 4, "frames that may wait for the decoder; beyond, frames are dropped and "
           "counted", DAEMON, metavar="N"),
    Option("stats-interval", float, 30.0, "seconds between statistics lines in the log (0 = off)",
           DAEMON, metavar="S"),
    Option("flush-timeout", float, 5.0, "seconds to flush the serial queue when stopping", DAEMON, metavar="S"),
    Option("log-level", str, "info", "log level", DAEMON,
           choices=("debug", "info", "warning", "error")),
)

BY_KEY = {o.key: o for o in OPTIONS}


class Settings(dict):
    """The resolved settings; keys use underscores (``settings.serial_format``)."""

    def __getattr__(self, key: str) -> Any:
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None


def check_value(opt: Option, value: Any, where: str) -> Any:
    """Validate one value against its option's type and choices."""
    t = opt.type
    if t is bool:
        ok = isinstance(value, bool)
    elif t is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif t is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    else:
        ok = isinstance(value, str)
    if not ok:
        raise ConfigError(f"{where}: {opt.name} must be {t.__name__}, got {value!r}")
    if opt.choices and value not in opt.choices:
        raise ConfigError(f"{where}: {opt.name} must be one of {', '.join(opt.choices)}, got {value!r}")
    if t in (int, float) and opt.name not in ("black-level",) and value < 0:
        raise ConfigError(f"{where}: {opt.name} must not be negative, got {value!r}")
    return value


def read_config_file(path: str | os.PathLike) -> dict:
    """Settings from a TOML file; unknown keys and wrong types are errors naming the file."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the config file: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    out = {}
    for k, v in raw.items():
        opt = BY_KEY.get(k.replace("-", "_"))
        if opt is None or opt.cli_only:
            near = ", ".join(sorted(o.name for o in OPTIONS if not o.cli_only))
            raise ConfigError(f"{p}: unknown key {k!r} (known keys: {near})")
        out[opt.key] = check_value(opt, v, str(p))
    return out


def default_config_path(env: dict | None = None) -> Path | None:
    """``/etc/occ-rx/occ-rx.toml`` when running under systemd and the file exists."""
    from receiver.service.sdnotify import under_systemd

    env = os.environ if env is None else env
    explicit = env.get("OCC_RX_CONFIG")
    if explicit:
        return Path(explicit)
    if under_systemd(env) and DEFAULT_CONFIG_PATH.exists():
        return DEFAULT_CONFIG_PATH
    return None


def add_options(parser: argparse.ArgumentParser) -> None:
    """Add every option to a parser; defaults are suppressed so given options can be told apart."""
    groups: dict[str, argparse._ArgumentGroup] = {}
    for opt in OPTIONS:
        g = groups.get(opt.group) or groups.setdefault(opt.group, parser.add_argument_group(opt.group))
        flag = f"--{opt.name}"
        shown = "" if opt.default is None else f" (default: {opt.default})"
        kw: dict[str, Any] = {"dest": opt.key, "default": argparse.SUPPRESS, "help": opt.help + shown}
        if opt.type is bool:
            g.add_argument(flag, action=argparse.BooleanOptionalAction, **kw)
        else:
            kw["type"] = opt.type
            if opt.choices:
                kw["choices"] = opt.choices
            if opt.metavar:
                kw["metavar"] = opt.metavar
            g.add_argument(flag, **kw)


def resolve(cli: dict, file_values: dict | None = None) -> Settings:
    """Defaults, then the file's values, then the command line's."""
    s = Settings({o.key: o.default for o in OPTIONS})
    for src, where in ((file_values or {}, "config"), (cli, "command line")):
        for k, v in src.items():
            if k in BY_KEY:
                s[k] = check_value(BY_KEY[k], v, where)
    if s.stdout is None:
        s["stdout"] = s.serial is None
    for k in ("frame_queue", "serial_queue", "threads"):
        if s[k] < 1:
            raise ConfigError(f"{BY_KEY[k].name} must be at least 1, got {s[k]}")
    return s


def load_settings(cli: dict, config_path: str | os.PathLike | None, env: dict | None = None
                  ) -> tuple[Settings, Path | None]:
    """Resolve the settings, reading ``config_path`` (or the service default)."""
    path = Path(config_path) if config_path else default_config_path(env)
    file_values = read_config_file(path) if path else {}
    return resolve(cli, file_values), path


def scene_overrides(s: Settings) -> dict:
    """The SceneInfo fields that options set (only those given)."""
    out: dict[str, Any] = {}
    if s.gamma is not None:
        g = s.gamma
        if g == "linear":
            out["gamma"] = 1.0
        elif g == "srgb":
            out["gamma"] = "srgb"
        else:
            try:
                out["gamma"] = float(g)
            except ValueError:
                raise ConfigError(f"gamma must be srgb, linear or a number, got {g!r}") from None
    if s.channel is not None:
        out["channel"] = s.channel
    if s.black_level is not None:
        out["black_level"] = float(s.black_level)
    return out


def link_from(s: Settings, base):
    """``base`` LinkParams with the given overrides applied (validated)."""
    from dataclasses import replace

    from receiver.phy.link import LinkError

    kw = {k: s[k] for k in ("exposure_us", "row_period_us", "symbol_us") if s[k] is not None}
    try:
        return replace(base, **kw) if kw else base
    except LinkError as e:
        raise ConfigError(str(e)) from None


def framing_from(s: Settings, base):
    from dataclasses import replace

    from receiver.phy.framing import FramingError

    kw = {k: s[k] for k in ("header", "data_bits", "stuff_every", "trailer") if s[k] is not None}
    try:
        return replace(base, **kw) if kw else base
    except FramingError as e:
        raise ConfigError(str(e)) from None
