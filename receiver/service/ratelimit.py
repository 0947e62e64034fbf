"""Warnings of a long-running daemon, rolled up by kind: a bounded log whatever the input.

A warning's *kind* is its text with every number replaced by ``#`` (``"3 outlying row(s)
repaired: [4, 9]"`` and ``"1 outlying row(s) repaired: [7]"`` are one kind).  Within one
interval (the daemon's statistics interval) the first warning of a kind is logged with the
frame it came from; later ones of that kind are only counted, and :meth:`WarningLimiter.roll_up`
returns one line with what was held back.  So a camera that sees no source logs one line per
interval, not thirty a second, and memory holds at most ``max_kinds`` keys.
"""

from __future__ import annotations

import logging
import re
import time
from typing import Callable

_NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?")
_LIST = re.compile(r"\[[^\]]*\]")
OTHER = "(other kinds)"


def warning_kind(text: str) -> str:
    """The kind of a warning: its text with lists and numbers blanked out."""
    return _NUMBER.sub("#", _LIST.sub("[...]", text)).strip()


class WarningLimiter:
    """At most one log line per kind of warning per ``interval`` seconds, counts of the rest.

    Args:
        logger: where the lines go.
        interval: seconds of one roll-up period (the daemon passes its statistics interval).
        max_kinds: kinds tracked per period; further kinds are counted together as
            :data:`OTHER`, so a stream of ever new texts cannot grow memory.
        clock: seconds, monotonic (injectable for tests).
        auto_roll: start a new period by itself once ``interval`` has passed; off when the
            owner calls :meth:`roll_up` on its own schedule (the daemon's statistics line).
    """

    def __init__(self, logger: logging.Logger, interval: float = 30.0, max_kinds: int = 64,
                 clock: Callable[[], float] = time.monotonic, auto_roll: bool = True) -> None:
        self.logger = logger
        self.auto_roll = auto_roll
        self.interval = float(interval) if interval and interval > 0 else 30.0
        self.max_kinds = int(max_kinds)
        self.clock = clock
        self._period_start = clock()
        self._held: dict[str, int] = {}  # kind -> warnings of this kind held back in this period
        self.total = 0  # warnings seen, logged or not

    def warn(self, text: str, where: str = "", level: int = logging.WARNING) -> bool:
        """Report one warning (``where``: e.g. ``"frame 12"``); True if it was logged."""
        self.total += 1
        self._maybe_roll()
        kind = warning_kind(text)
        if kind not in self._held and len(self._held) >= self.max_kinds:
            kind = OTHER
        if kind in self._held:
            self._held[kind] += 1
            return False
        self._held[kind] = 0
        self.logger.log(level, "%s%s", f"{where}: " if where else "", text)
        return True

    def _maybe_roll(self) -> None:
        if self.auto_roll and self.clock() - self._period_start >= self.interval:
            line = self.roll_up()
            if line:
                self.logger.warning("%s", line)

    def roll_up(self) -> str:
        """Start a new period; returns the line that sums up what the last one held back ('' if nothing)."""
        held = {k: n for k, n in self._held.items() if n}
        dt = self.clock() - self._period_start
        self._held.clear()
        self._period_start = self.clock()
        if not held:
            return ""
        parts = [f"{n} x {k!r}" for k, n in sorted(held.items(), key=lambda kv: -kv[1])]
        return f"repeated warnings in the last {dt:.0f} s (not logged one by one): " + "; ".join(parts)

    def kinds(self) -> int:
        return len(self._held)
