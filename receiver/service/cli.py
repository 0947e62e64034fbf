"""``occ-rx``: the receiver's command line, for live cameras and for replay.

    occ-rx --replay captured/                      decode a capture, JSON lines to stdout
    occ-rx --camera picamera2 --serial /dev/ttyAMA0
    occ-rx --config /etc/occ-rx/occ-rx.toml        (what the systemd unit runs)
    occ-rx SUBCOMMAND ...                          tools, see SUBCOMMANDS below

Packets go to standard output as JSON lines (docs/spec.md section 3) unless a serial port is set;
the log goes to standard error (with ``<N>`` syslog priority prefixes and no timestamps
under systemd, so journald keeps the levels).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import sys
import threading
from typing import Any

from receiver import __version__
from receiver.service.config import DEFAULT_CONFIG_PATH, ConfigError, add_options, load_settings
from receiver.service.sdnotify import under_systemd

# Subcommands: ``occ-rx NAME ARGS...`` calls ``module:function(ARGS)``, which returns an exit
# code.  Add a tool by adding a line here; the module is imported only when it is run.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "bench": ("receiver.tools.bench:main", "measure decode speed on this machine"),
    "probe": ("receiver.tools.probe:main", "measure a camera's row period and exposure (docs/pi.md)"),
    "validate": ("receiver.tools.grid:main", "measure the equalizers over exposure x row period x SNR "
                 "(the table --equalizer auto reads)"),
}

EXAMPLES = f"""\
examples:
  occ-rx --replay captured/                       print the packets of a capture as JSON lines
  occ-rx --replay captured/ --equalizer none      the same with the plain (threshold) equalizer
  occ-rx --camera picamera2 --exposure-us 444 --serial /dev/ttyAMA0
  occ-rx --camera v4l2 --device /dev/video0 --record /var/lib/occ-rx/session1
  occ-rx --config {DEFAULT_CONFIG_PATH}        every long option is also a TOML key

subcommands:
""" + "\n".join(f"  occ-rx {name:<8} {desc}" for name, (_, desc) in SUBCOMMANDS.items()) + """

exit status: 0 done (or stopped by SIGTERM), 1 failure, 2 bad settings or input.
Config keys, serial formats and the systemd service: docs/daemon.md.
"""


class JournalFormatter(logging.Formatter):
    """``<N>name: message`` with syslog priorities, as journald reads them from stderr."""

    PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3, logging.CRITICAL: 2}

    def format(self, record: logging.LogRecord) -> str:
        prio = self.PRIORITY.get(record.levelno, 6)
        text = super().format(record)
        return "\n".join(f"<{prio}>{line}" for line in text.splitlines() or [""])


def setup_logging(level: str = "info", journal: bool | None = None, stream=None) -> None:
    journal = under_systemd() and bool(os.environ.get("JOURNAL_STREAM") or os.environ.get("INVOCATION_ID")) \
        if journal is None else journal
    handler = logging.StreamHandler(stream or sys.stderr)
    if journal:
        handler.setFormatter(JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s",
                                               datefmt="%H:%M:%S"))
    root = logging.getLogger("occ-rx")
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    root.propagate = False


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="occ-rx",
        description="Receive rolling-shutter optical camera communication: decode the packets an LED "
                    "sends in each camera frame and publish them as JSON lines (stdout or a serial port). "
                    "One command for a live camera and for replaying a capture directory.",
        epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"occ-rx {__version__}")
    p.add_argument("--config", metavar="PATH", default=None,
                   help=f"TOML config file whose keys are the long options (default under systemd: "
                        f"{DEFAULT_CONFIG_PATH} if it exists)")
    add_options(p)
    return p


def run_subcommand(name: str, argv: list[str]) -> int:
    target, _ = SUBCOMMANDS[name]
    mod_name, func_name = target.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as e:
        if e.name == mod_name:
            print(f"occ-rx: the '{name}' subcommand is not available in this installation ({mod_name} "
                  f"is missing)", file=sys.stderr)
            return 2
        raise
    return int(getattr(mod, func_name)(argv) or 0)


class _StoppedEarly(BaseException):
    """SIGTERM/SIGINT came before the daemon was running: nothing to finish, exit 0."""


def _stop_early(signum: int, frame: object) -> None:
    raise _StoppedEarly(signal.Signals(signum).name)


def main(argv: list[str] | None = None, *, daemon_kwargs: dict[str, Any] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SUBCOMMANDS:
        return run_subcommand(argv[0], argv[1:])
    # a stop signal while settings are read and the decoder is built ends the process with 0 at once
    # (the daemon's own handlers take over once it runs); the caller's handlers come back at the end
    early = {}
    if threading.current_thread() is threading.main_thread():
        early = {sig: signal.signal(sig, _stop_early) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        return _main(argv, daemon_kwargs)
    except _StoppedEarly as e:
        logging.getLogger("occ-rx").info("stopped by %s while starting", e)
        return 0
    finally:
        for sig, handler in early.items():
            signal.signal(sig, handler)


def _main(argv: list[str], daemon_kwargs: dict[str, Any] | None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    cli_values = {k: v for k, v in vars(ns).items() if k != "config"}
    setup_logging(cli_values.get("log_level", "info"))
    log = logging.getLogger("occ-rx")
    try:
        settings, config_path = load_settings(cli_values, ns.config)
    except ConfigError as e:
        log.error("%s", e)
        return 2
    setup_logging(settings.log_level)
    if config_path:
        log.info("settings from %s", config_path)

    from receiver.service.daemon import Daemon  # after argument parsing, so --help stays fast

    try:
        daemon = Daemon(settings, cli_values=cli_values, config_path=config_path, **(daemon_kwargs or {}))
    except ConfigError as e:  # a sink that cannot be built from these settings (a bad callsign, broker)
        log.error("%s", e)
        return 2
    previous = daemon.install_signal_handlers()  # from here a stop signal finishes the frame in hand
    try:
        code = daemon.run()
    except Exception as e:  # the decoder or a backend could not be built: say what, no traceback
        log.error("%s: %s", type(e).__name__, e)
        log.debug("details", exc_info=True)
        code = 1
    finally:
        daemon.restore_signal_handlers(previous)
    if code == 2:
        pass  # bad settings or input: the error said it all
    elif settings.replay:
        print(daemon.summary(), file=sys.stderr)
    elif code == 0:
        log.info("stopped: %s", daemon.summary().replace("\n", "; "))
    return code


if __name__ == "__main__":
    sys.exit(main())
