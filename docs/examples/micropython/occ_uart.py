# occ_uart.py: read occ-rx's JSON lines from a UART on a MicroPython board (RP2040, ESP32, ...).
#
# Wiring: the receiver's TX (Raspberry Pi GPIO 14, /dev/serial0) to the board's RX pin, and GND
# to GND; 3.3 V levels on both sides.  On the Pi: occ-rx --serial /dev/serial0 --baud 115200.
#
# Copy this file to the board (mpremote cp occ_uart.py :) and run it (mpremote run occ_uart.py),
# or import it from main.py and pass your own handler to run().  Only MicroPython's built-in
# json and machine modules are used.  Lines are bounded (MAX_LINE bytes): a longer line, or one
# that is not JSON (half a line after the receiver's port came back), is dropped and counted.
# Lines of a class other than packet and message (stats, or any later class) are skipped, as
# docs/spec.md section 3 asks of a reader.  The parsing part (LineReader, parse) runs under CPython too,
# which is how the project tests it.

import json

MAX_LINE = 2600  # a 1 KiB message line (hex and text) fits


class LineReader:
    """Collect bytes into whole lines; feed(chunk) returns the complete lines (bytes, no \\n)."""

    def __init__(self, max_line=MAX_LINE):
        self.buf = bytearray()
        self.max_line = max_line
        self.dropped = 0  # lines longer than max_line
        self._skipping = False

    def feed(self, chunk):
        lines = []
        for b in chunk:
            if b == 10:  # \n
                if not self._skipping and self.buf:
                    lines.append(bytes(self.buf))
                self.buf = bytearray()
                self._skipping = False
            elif not self._skipping:
                self.buf.append(b)
                if len(self.buf) > self.max_line:
                    self.dropped += 1
                    self.buf = bytearray()
                    self._skipping = True
        return lines


def parse(raw):
    """('packet', dict), ('message', dict), ('skip', None) for other classes, ('bad', None)."""
    try:
        line = json.loads(raw.decode())
    except (ValueError, UnicodeError):
        return "bad", None
    if not isinstance(line, dict):
        return "bad", None
    cls = line.get("class", "packet")
    if cls == "packet" and "data_bits" in line:
        return "packet", line
    if cls == "message":
        return "message", line
    return "skip", None


def show(kind, line):
    if kind == "packet":
        print("packet", line.get("frame"), line.get("row"), line.get("data_hex", line.get("data_bits")))
    else:
        print("message", line.get("id"), line.get("text", line.get("data_hex")))


def run(uart_id=1, baud=115200, rx=None, handler=show):
    """Read the UART forever and call handler(kind, line) for every packet and message."""
    import time
    from machine import UART, Pin

    uart = UART(uart_id, baudrate=baud, rx=Pin(rx)) if rx is not None else UART(uart_id, baudrate=baud)
    reader = LineReader()
    counts = {"packet": 0, "message": 0, "skip": 0, "bad": 0}
    while True:
        chunk = uart.read(256)
        if not chunk:
            time.sleep_ms(2)
            continue
        for raw in reader.feed(chunk):
            kind, line = parse(raw)
            counts[kind] += 1
            if line is not None:
                handler(kind, line)


if __name__ == "__main__":
    run()
