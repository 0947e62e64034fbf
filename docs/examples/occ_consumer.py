#!/usr/bin/env python3
"""A small consumer of occ-rx's JSON lines (docs/spec.md section 3): packets and messages, nothing else.

    python3 occ_consumer.py /dev/ttyUSB0              # the receiver's serial port (needs pyserial)
    python3 occ_consumer.py /dev/ttyUSB0 --baud 115200
    occ-rx --replay captured/ | python3 occ_consumer.py -        # standard input
    python3 occ_consumer.py - --stats < lines.jsonl              # also show the stats lines

Every line is one JSON object with a ``class``: ``packet`` (or no class: a receiver older than
the classes), ``message`` or ``stats``.  This consumer prints packets and messages, prints stats
lines only with ``--stats``, and skips any other class, counting it, as docs/spec.md section 3 asks of a
reader.  A line that is not JSON (half a line after the receiver's serial port came back) is
skipped and counted.  A serial port that vanishes is reopened every second.  Ctrl-C (SIGINT) or
SIGTERM prints what was seen to standard error and exits 0.

Only the standard library, plus pyserial for a serial port.  Copy it and change :func:`handle`.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time


class Counts:
    def __init__(self) -> None:
        self.packet = self.message = self.stats = self.other = self.bad = 0

    def __str__(self) -> str:
        return (f"{self.packet} packets, {self.message} messages, {self.stats} stats lines, "
                f"{self.other} lines of other classes skipped, {self.bad} bad lines skipped")


def handle(line: dict, counts: Counts, show_stats: bool = False, out=sys.stdout) -> None:
    """What to do with one line: here, print it."""
    cls = line.get("class", "packet")
    when = line.get("time", "")
    if cls == "packet":
        counts.packet += 1
        print(f"packet  {when} frame {line['frame']} row {line['row']}: {line.get('data_hex', line['data_bits'])}",
              file=out, flush=True)
    elif cls == "message":
        counts.message += 1
        body = line["text"] if "text" in line else line.get("data_hex", "")
        print(f"message {when} id {line.get('id', '?')} ({line.get('bytes', '?')} bytes): {body!r}",
              file=out, flush=True)
    elif cls == "stats":
        counts.stats += 1
        if show_stats:
            keys = ("frames_in", "frames_decoded", "frames_dropped", "packets")
            print(f"stats   {when} " + ", ".join(f"{k} {line[k]}" for k in keys if k in line), file=out, flush=True)
    else:
        counts.other += 1  # a class this consumer does not know: skip it


def consume(lines, counts: Counts, show_stats: bool = False) -> None:
    """Handle every line of an iterable of text lines (blank lines are skipped)."""
    for text in lines:
        text = text.strip()
        if not text:
            continue
        try:
            line = json.loads(text)
            if not isinstance(line, dict):
                raise ValueError("not an object")
            handle(line, counts, show_stats)
        except (ValueError, KeyError):
            counts.bad += 1


def serial_lines(port: str, baud: int):
    """Text lines from a serial port, reopened every second while it is missing."""
    import serial  # pyserial

    buf = b""
    while True:
        try:
            with serial.Serial(port, baud, timeout=0.5) as s:
                while True:
                    buf += s.read(4096)
                    *whole, buf = buf.split(b"\n")
                    for raw in whole:
                        yield raw.decode("utf-8", "replace")
        except (serial.SerialException, OSError) as e:
            print(f"occ_consumer: {port}: {e}; reopening in 1 s", file=sys.stderr, flush=True)
            buf = b""
            time.sleep(1.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Print the packets and messages of occ-rx's JSON lines.")
    ap.add_argument("port", help="serial port (e.g. /dev/ttyUSB0), or - for standard input")
    ap.add_argument("--baud", type=int, default=115200, help="serial line speed (default 115200)")
    ap.add_argument("--stats", action="store_true", help="print the stats lines too")
    args = ap.parse_args(argv)
    counts = Counts()

    def stop(*_):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)  # also where it was started with SIGINT ignored (a background job)
    try:
        if args.port == "-":
            consume(sys.stdin, counts, args.stats)
        else:
            try:
                import serial  # noqa: F401
            except ModuleNotFoundError:
                print("occ_consumer: reading a serial port needs pyserial (pip install pyserial)", file=sys.stderr)
                return 2
            consume(serial_lines(args.port, args.baud), counts, args.stats)
    except KeyboardInterrupt:
        pass
    print(f"occ_consumer: {counts}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
