"""Settings of ``occ-rx``: one table of options serves the command line and the TOML file.

Every long option ``--some-thing`` is also a TOML key ``some-thing`` (``some_thing`` is
accepted too).  Precedence: built-in default < config file < command line.  The config
file is ``--config PATH``; when the process runs under systemd without ``--config``, the
default ``/etc/occ-rx/occ-rx.toml`` is read if it exists.
"""

from __future__ import annotations

import argparse
import math
import os
import stat
import tomllib
from dataclasses import dataclass, replace
from pathlib import Path
from collections.abc import Mapping
from typing import Any, Callable

from receiver.frontend.ambient import PRIME_FRAMES
from receiver.messages.profile import DEFAULT_PROFILE, PROFILES, get_profile
from receiver.phy.framing import Framing, FramingError
from receiver.phy.link import LinkError, LinkParams
from receiver.phy.sensors import SensorError, SensorMode, lookup
from receiver.service.sdnotify import under_systemd

from receiver.phy.gamma import parse_gamma

DEFAULT_CONFIG_PATH = Path("/etc/occ-rx/occ-rx.toml")


class ConfigError(ValueError):
    """A bad setting; the message names the file or option and the problem."""


ROI_COLUMNS = 16  # the preprocessing's ROI width (PreprocessConfig.columns): narrower recordings never decode
MAX_CONFIG_BYTES = 1 << 20  # a config file is a few hundred bytes; anything larger is a mistake


def _gamma_text(v: str) -> str | None:
    try:
        g = parse_gamma(v)  # the one reading of a gamma (receiver.phy.gamma)
    except ValueError:
        return "must be srgb, linear or a positive number"
    return None if isinstance(g, str) or 0.1 <= g <= 10 else "must be srgb, linear or a number from 0.1 to 10"


def _bits_text(v: str) -> str | None:
    if not 1 <= len(v) <= 64 or set(v) - {"0", "1"}:
        return "must be 1 to 64 characters 0 and 1"
    return None


def _record_columns(v: int) -> str | None:
    if v == 0 or ROI_COLUMNS <= v <= 65535:
        return None
    return f"must be 0 (whole frames) or {ROI_COLUMNS} to 65535 (the decoder needs a {ROI_COLUMNS}-column ROI)"


def _fourcc(v: str) -> str | None:
    return None if len(v) == 4 and v.isascii() and v.isprintable() else "must be 4 printable characters"


@dataclass(frozen=True)
class Option:
    name: str  # long option without dashes, e.g. "serial-format"
    type: type  # str, int, float, bool
    default: Any
    help: str
    group: str
    choices: tuple[Any, ...] | None = None
    metavar: str | None = None
    range: tuple[float, float] | None = None  # inclusive bounds of a number
    check: Callable[[Any], str | None] | None = None  # returns what is wrong, or None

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
    Option("camera-num", int, 0, "camera index (picamera2 backend)", SOURCE, metavar="N", range=(0, 16)),
    Option("fourcc", str, "MJPG", "V4L2 pixel format (v4l2 backend)", SOURCE, check=_fourcc),
    Option("width", int, 1920, "live frame width in pixels", SOURCE, metavar="PX", range=(16, 16384)),
    Option("height", int, 1080, "live frame height in pixels", SOURCE, metavar="PX", range=(16, 16384)),
    Option("fps", float, 30.0, "live frame rate", SOURCE, range=(0.1, 1000)),
    Option("gain", float, 1.0, "analogue gain (picamera2 backend)", SOURCE, range=(1, 64)),
    Option("picamera2-stream", str, "main", "picamera2 stream to decode: main (processed, ISP set for clean "
           "bands) or raw (the sensor's Bayer data, green sites, linear); docs/pi.md", SOURCE, choices=("main", "raw")),
    Option("raw-format", str, None, "raw stream format, e.g. SRGGB10_CSI2P (default: the sensor mode's)", SOURCE,
           metavar="FMT"),
    Option("gamma", str, None, "camera transfer function: srgb, linear or a power g "
           "(live default srgb; replay: capture.json)", SOURCE, check=_gamma_text),
    Option("channel", str, None, "colour plane carrying the signal (live default green)", SOURCE,
           choices=("red", "green", "blue", "gray")),
    Option("keep-channel", bool, False, "decode the channel's plane whatever the others show (default: where more "
           "than 2 %% of the source's rows are at full scale there, the brightest colour plane that does not clip, "
           "or the one that clips least; a plane that does not clip and has twice its light, as a coloured LED "
           "gives; and back once it no longer clips and is at least half as bright)", SOURCE),
    Option("black-level", float, None, "black level in pixel units (live default 0)", SOURCE, metavar="DN",
           range=(0, 65535)),
    Option("exposure-us", float, None, "exposure in microseconds (live: requested, default 444; replay: "
           "overrides the declared one)", LINK, metavar="US", range=(1, 1e6)),
    Option("row-period-us", float, None, "row period Ts in microseconds (default 18.904)", LINK, metavar="US",
           range=(0.1, 1000)),
    Option("symbol-us", float, None, "Manchester chip time in microseconds (default 94.5)", LINK, metavar="US",
           range=(0.1, 1e5)),
    Option("header", str, None, "packet header bits (default 11111)", LINK, metavar="BITS", check=_bits_text),
    Option("data-bits", int, None, "data bits per packet (default 42)", LINK, metavar="N", range=(1, 1024)),
    Option("stuff-every", int, None, "a stuffed bit after every N data bits (default 3)", LINK, metavar="N",
           range=(0, 1024)),
    Option("trailer", str, None, "packet trailer bits (default 0)", LINK, metavar="BITS", check=_bits_text),
    Option("equalizer", str, "auto", "equalizer: auto (per scene the cheapest one measured to hold at its "
           "ESR, rows per chip and SNR: models/validation.json), cae (the convolutional autoencoder), cae-fast "
           "(its convolution-only sibling, cheaper), none (plain threshold), mlse, cae+mlse (cae, then mlse over "
           "only the rows of a packet the packet train shows cae lost), cae-fast+mlse or any other the receiver "
           "offers", DECODE, metavar="NAME"),
    Option("model", str, None, "ONNX model file (default: the shipped model nearest the scene's ESR)",
           DECODE, metavar="PATH"),
    Option("threads", int, 1, "onnxruntime threads", DECODE, metavar="N", range=(1, 64)),
    Option("sync-threshold", float, 0.5, "Pearson correlation with the trailer+header template that makes a "
           "sync candidate", DECODE, metavar="R", range=(0, 1)),
    Option("min-bit-margin", float, 0.05, "publish a packet only if its weakest payload bit's chip difference "
           "(0..1 scale) is at least this; together with the header, stuffed-bit and trailer checks",
           DECODE, metavar="M", range=(0, 1)),
    Option("max-violations", int, 0, "header, stuffed-bit and trailer checks a published packet may fail",
           DECODE, metavar="N", range=(0, 64)),
    Option("calibrate-every", int, 30, "measure the true exposure and chip time from the first 3 frames, "
           "then every N-th, and decode with the tracked estimate once it decodes better than the declared "
           "figures on the same frames (0: off, trust the declared figures)",
           DECODE, metavar="N",
           range=(0, 100000)),
    Option("prime-frames", int, PRIME_FRAMES, "a stream's first N frames are held and measured for a static ambient "
           "pattern over the source and the room light's flicker before they are decoded, in order (a start-up "
           "delay of N frames; 0: off)",
           DECODE, metavar="N", range=(0, 256)),
    Option("min-activity", float, 1.3, "decode a frame only while the source's rows change from frame to frame by "
           "at least this many times their noise (pooled over 8 frames; a steady or saturated source reads 1 or "
           "less, and its noise alone would pass short packets' checks now and then; once decoding, frames stay "
           "decoded down to 1.2 or R if lower; 0: decode every frame)",
           DECODE, metavar="R", range=(0, 100)),
    Option("max-bin", int, 8, "source columns averaged into each of the ROI's 16 at most, where it pays: the SNR on "
           "its own columns under 16 dB, or a scene only mlse holds at (1: the ROI's own columns always)",
           DECODE, metavar="N", range=(1, 64)),
    Option("serial", str, None, "publish packets on this serial port (e.g. /dev/ttyAMA0, /dev/ttyUSB0)",
           OUTPUT, metavar="PORT"),
    Option("baud", int, 115200, "serial line speed", OUTPUT, range=(50, 4000000)),
    Option("serial-format", str, "jsonl", "jsonl: the JSON lines of standard output; kiss: raw KISS data "
           "frames carrying the packet's data bytes; ax25: the same bytes in AX.25 UI frames inside KISS "
           "(for direwolf's kissutil, kissattach, APRS clients)", OUTPUT, choices=("jsonl", "kiss", "ax25")),
    Option("serial-queue", int, 1024, "packets that may wait while the port is gone; beyond, the oldest "
           "are dropped and counted", OUTPUT, metavar="N", range=(1, 1000000)),
    Option("serial-write-timeout", float, 2.0, "seconds the port may take no byte before it counts as failed "
           "(then it is reopened)", OUTPUT, metavar="S",
           range=(0.01, 3600)),
    Option("stdout", bool, None, "also write JSON lines to standard output (default: only when no "
           "serial port or MQTT broker is set)", OUTPUT),
    Option("output", str, "packets", "packets: every verified packet (docs/spec.md section 3 lines); "
           "messages: the messages occ-tx sent, reassembled, checked and published once each (class "
           "message, section 6)", OUTPUT, choices=("packets", "messages")),
    Option("profile", str, DEFAULT_PROFILE, "message profile, the transmitter's (occ-tx --profile); sets the "
           "packets' data bits", OUTPUT, choices=tuple(PROFILES)),
    Option("record", str, None, "record the frames as a capture directory (replayable)", RECORD, metavar="DIR"),
    Option("record-columns", int, 64, "columns kept around the source when recording (0 = whole frame)",
           RECORD, metavar="N", check=_record_columns),
    Option("record-format", str, "png", "frame files of the recording", RECORD, choices=("png", "npy")),
    Option("record-force", bool, False, "record into a directory that is not empty (files there may be "
           "overwritten)", RECORD),
    Option("frame-queue", int, 4, "frames that may wait for the decoder; beyond, frames are dropped and "
           "counted", DAEMON, metavar="N", range=(1, 1024)),
    Option("stats-interval", float, 30.0, "seconds between statistics lines in the log (0 = off)",
           DAEMON, metavar="S", range=(0, 86400)),
    Option("flush-timeout", float, 5.0, "seconds to flush the serial queue when stopping", DAEMON, metavar="S",
           range=(0, 3600)),
    Option("stall-timeout", float, 20.0, "seconds without a frame from a streaming camera after which it counts "
           "as hung and is reopened", DAEMON, metavar="S", range=(1, 3600)),
    Option("log-level", str, "info", "log level", DAEMON,
           choices=("debug", "info", "warning", "error")),
)

# The camera table (receiver/phy/sensors.py, issue 12): a named sensor mode gives the row period
# and, for a live camera, the exposure step the sensor applies.  --row-period-us still wins.
OPTIONS += (
    Option("camera-model", str, None, "camera table entry giving the row period (and, live, the exposure "
           "step), e.g. imx219-1080p, imx477-2028x1080, imx708-1080p, ov5647-1080p, uvc-1080p30; "
           "--row-period-us overrides its row period (docs/cameras.md)", LINK, metavar="NAME"),
)

# -- consumers (issue 14, item 5): line classes, stats lines, the MQTT sink, AX.25 over KISS ---------
CONSUMERS, MQTT = "consumers (stats lines, AX.25)", "mqtt (one topic per receiver)"

CONSUMER_OPTIONS: tuple[Option, ...] = (
    Option("stats-lines", bool, False, "publish a stats line (\"class\": \"stats\") on every sink every "
           "stats-interval seconds and when the run ends", CONSUMERS),
    Option("ax25-source", str, None, "source callsign of the AX.25 UI frames of --serial-format ax25 "
           "(your callsign, e.g. N0CALL-1)", CONSUMERS, metavar="CALL"),
    Option("ax25-dest", str, "OCCRX", "destination callsign of the AX.25 UI frames", CONSUMERS, metavar="CALL"),
    Option("mqtt", str, None, "publish every line to this MQTT broker (HOST or HOST:PORT; needs paho-mqtt: "
           "pip install 'occ-rx[mqtt]')", MQTT, metavar="HOST[:PORT]"),
    Option("mqtt-id", str, None, "this receiver's topic level (default: the host name)", MQTT, metavar="ID"),
    Option("mqtt-topic", str, "occ-rx", "topic prefix: lines go to PREFIX/ID/packet, /message, /stats; "
           "PREFIX/ID/status is a retained online/offline", MQTT, metavar="PREFIX"),
    Option("mqtt-qos", int, 1, "MQTT quality of service of the lines", MQTT, choices=(0, 1, 2)),
    Option("mqtt-queue", int, 1024, "lines that may wait while the broker is gone (unacknowledged ones "
           "included); beyond, the oldest are dropped and counted", MQTT, metavar="N", range=(1, 1000000)),
    Option("mqtt-username", str, None, "MQTT user name", MQTT, metavar="NAME"),
    Option("mqtt-password", str, None, "MQTT password (better in the config file than on the command line)",
           MQTT, metavar="PASSWORD"),
    Option("mqtt-tls", bool, False, "connect with TLS (default port 8883), verifying the broker's certificate "
           "against the system's CAs or mqtt-ca", MQTT),
    Option("mqtt-ca", str, None, "CA certificate file (PEM) that signed the broker's certificate; implies "
           "mqtt-tls", MQTT, metavar="FILE"),
)
OPTIONS += CONSUMER_OPTIONS


def check_consumers(s: "Settings") -> None:
    """The AX.25 callsigns and the MQTT broker and topic, checked when the settings are resolved
    (so that a bad value in a reloaded config file keeps the previous settings)."""
    if s.serial_format == "ax25" and not s.ax25_source:
        raise ConfigError("serial-format ax25 needs ax25-source, the callsign the frames come from (e.g. N0CALL-1)")
    if s.ax25_source:
        from receiver.io.ax25 import Ax25Error, UiFramer

        try:
            UiFramer.parse(s.ax25_source, s.ax25_dest)
        except Ax25Error as e:
            raise ConfigError(str(e)) from None
    if s.mqtt:
        from receiver.io.mqtt import check_topic, parse_broker
        from receiver.io.sinks import SinkError

        try:
            parse_broker(s.mqtt, bool(s.mqtt_tls or s.mqtt_ca))
            check_topic(s.mqtt_topic, s.mqtt_id if s.mqtt_id is not None else "receiver")
        except SinkError as e:
            raise ConfigError(str(e)) from None

BY_KEY = {o.key: o for o in OPTIONS}


def camera_mode(s: "Settings") -> SensorMode | None:
    """The camera table entry ``--camera-model`` names, or None; a wrong name is a ConfigError."""
    if not s.get("camera_model"):
        return None
    try:
        return lookup(s["camera_model"])
    except SensorError as e:
        raise ConfigError(f"camera-model: {e}") from None


class Settings(dict):
    """The resolved settings; keys use underscores (``settings.serial_format``)."""

    def __getattr__(self, key: str) -> Any:
        try:
            return self[key]
        except KeyError:
            raise AttributeError(key) from None


def _fmt(x: float) -> str:
    return f"{x:g}"


def check_value(opt: Option, value: Any, where: str) -> Any:
    """Validate one value against its option's type, range and choices; ConfigError names the option."""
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
    if t is float and not math.isfinite(value):
        raise ConfigError(f"{where}: {opt.name} must be a finite number"
                          + (f" from {_fmt(opt.range[0])} to {_fmt(opt.range[1])}" if opt.range else "")
                          + f", got {value!r}")
    if opt.choices and value not in opt.choices:
        raise ConfigError(f"{where}: {opt.name} must be one of {', '.join(map(str, opt.choices))}, got {value!r}")
    if opt.range is not None and not opt.range[0] <= value <= opt.range[1]:
        raise ConfigError(f"{where}: {opt.name} must be from {_fmt(opt.range[0])} to {_fmt(opt.range[1])}, "
                          f"got {value!r}")
    if opt.check is not None:
        problem = opt.check(value)
        if problem:
            raise ConfigError(f"{where}: {opt.name} {problem}, got {value!r}")
    return value


def read_config_file(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Settings from a TOML file; unknown keys and wrong types are errors naming the file."""
    p = Path(path)
    try:
        st = os.stat(p)
        if not stat.S_ISREG(st.st_mode):  # a FIFO or a device would block or never end
            raise ConfigError(f"{p}: the config file is not a regular file")
        if st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{p}: the config file is {st.st_size} bytes, more than {MAX_CONFIG_BYTES} allowed")
        with open(p, "rb") as f:
            raw = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read the config file: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: not UTF-8 text (byte {e.start}); TOML files must be UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    out = {}
    for k, v in raw.items():
        opt = BY_KEY.get(k.replace("-", "_"))
        if opt is None:
            near = ", ".join(sorted(o.name for o in OPTIONS))
            raise ConfigError(f"{p}: unknown key {k!r} (known keys: {near})")
        out[opt.key] = check_value(opt, v, str(p))
    return out


def default_config_path(env: Mapping[str, str] | None = None) -> Path | None:
    """``/etc/occ-rx/occ-rx.toml`` when running under systemd and the file exists."""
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


def resolve(cli: Mapping[str, Any], file_values: Mapping[str, Any] | None = None) -> Settings:
    """Defaults, then the file's values, then the command line's."""
    s = Settings({o.key: o.default for o in OPTIONS})
    for src, where in ((file_values or {}, "config"), (cli, "command line")):
        for k, v in src.items():
            if k in BY_KEY:
                s[k] = check_value(BY_KEY[k], v, where)
    if s.stdout is None:
        s["stdout"] = s.serial is None and s.mqtt is None
    check_consumers(s)
    camera_mode(s)  # a wrong camera model name fails here, with the known names
    framing_from(s, Framing())  # so does a data-bits that contradicts the message profile
    return s


def load_settings(cli: Mapping[str, Any], config_path: str | os.PathLike[str] | None,
                  env: Mapping[str, str] | None = None
                  ) -> tuple[Settings, Path | None]:
    """Resolve the settings, reading ``config_path`` (or the service default)."""
    path = Path(config_path) if config_path else default_config_path(env)
    file_values = read_config_file(path) if path else {}
    return resolve(cli, file_values), path


def scene_overrides(s: Settings) -> dict[str, Any]:
    """The SceneInfo fields that options set (only those given)."""
    out: dict[str, Any] = {}
    if s.gamma is not None:
        try:
            out["gamma"] = parse_gamma(s.gamma)
        except ValueError as e:
            raise ConfigError(str(e)) from None
    if s.channel is not None:
        out["channel"] = s.channel
    if s.black_level is not None:
        out["black_level"] = float(s.black_level)
    mode = camera_mode(s)
    if mode is not None:
        out["camera_model"] = mode.name
    return out


def link_from(s: Settings, base: LinkParams) -> LinkParams:
    """``base`` LinkParams with the given overrides applied (validated)."""
    kw = {k: s[k] for k in ("exposure_us", "row_period_us", "symbol_us") if s[k] is not None}
    mode = camera_mode(s)
    if mode is not None and s.row_period_us is None:
        kw["row_period_us"] = mode.row_period_us
    try:
        return replace(base, **kw) if kw else base
    except LinkError as e:
        raise ConfigError(str(e)) from None


def framing_from(s: Settings, base: Framing) -> Framing:
    """``base`` Framing with the given overrides applied (validated); with ``--output messages``
    the data bits are the profile's."""
    kw = {k: s[k] for k in ("header", "data_bits", "stuff_every", "trailer") if s[k] is not None}
    if s.get("output") == "messages":
        prof = get_profile(s.get("profile") or DEFAULT_PROFILE)
        if kw.setdefault("data_bits", prof.data_bits) != prof.data_bits:
            raise ConfigError(f"data-bits {kw['data_bits']} contradicts profile {prof.name} "
                              f"({prof.data_bits} data bits a packet); leave data-bits out")
    try:
        return replace(base, **kw) if kw else base
    except FramingError as e:
        raise ConfigError(str(e)) from None
