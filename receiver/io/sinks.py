"""Where decoded packets go: standard output and a serial port.

Every sink has ``publish(line)`` (never blocks the decoder for long), ``close(timeout)``
and ``info()``.  A line is a :class:`receiver.types.Packet` or any other object with
``to_dict()``/``to_json_line()`` whose dict has a ``class`` (a message, a stats line): every
sink carries every class.  :class:`SerialSink` writes from its own thread: packets wait in a
bounded queue while the port is missing, the port is reopened with back-off, nothing
is lost within the queue's capacity, and every packet dropped beyond it is counted.

The serial writer counts the bytes the port really took (non-blocking writes, their return
values), so a packet is sent once: pyserial's own write timeout fires even after the last byte
went out, and a packet re-sent after it would arrive twice.  A packet cut short by a failed
write is sent again whole, after a marker that makes the consumer drop the partial one: a
newline for JSON lines, ``FESC`` before the next ``FEND`` for KISS and AX.25-in-KISS (an
invalid escape).
"""

from __future__ import annotations

import logging
import select
import sys
import threading
import time
from collections import deque
from typing import Any, Callable, Protocol, TextIO

from receiver.io import ax25, kiss
from receiver.types import JsonLine

log = logging.getLogger("occ-rx.sinks")

SERIAL_FORMATS = ("jsonl", "kiss", "ax25")


class SinkError(RuntimeError):
    pass


#: what ends a partial packet on the wire, per format, so the consumer drops it
RESYNC = {"jsonl": b"\n", "kiss": bytes((kiss.FESC,)), "ax25": bytes((kiss.FESC,))}


class WriteFailed(Exception):
    """A write to the port failed after ``written`` bytes of the packet went out."""

    def __init__(self, written: int, error: BaseException | str) -> None:
        super().__init__(str(error))
        self.written = written
        self.error = error


def packet_line(packet: JsonLine) -> str:
    """The docs/spec.md section 3 JSON line of a packet (``\\n``-terminated)."""
    return packet.to_json_line()


def line_payload(line: JsonLine) -> bytes | None:
    """The data bytes a binary format carries for a line: its ``data_hex`` (a packet's data bits,
    MSB first, zero-padded to whole bytes; a message's bytes), or None for a line without data
    (a stats line)."""
    hex_ = line.to_dict().get("data_hex")
    return None if hex_ is None else bytes.fromhex(hex_)


def encode_packet(packet: JsonLine, fmt: str, framer: ax25.UiFramer | None = None) -> bytes:
    """The bytes a line (a packet, a message, a stats line) becomes on a serial port.

    ``jsonl``: the JSON line, UTF-8.  ``kiss``: one KISS data frame (port 0) whose payload is
    :func:`line_payload`.  ``ax25``: one KISS data frame holding an AX.25 UI frame from
    ``framer``'s callsigns whose information field is :func:`line_payload`.  A line without data
    becomes ``b""`` (nothing is sent) in the binary formats.
    """
    if fmt == "jsonl":
        return packet_line(packet).encode("utf-8")
    if fmt not in SERIAL_FORMATS:
        raise SinkError(f"unknown serial format {fmt!r} (choose from {', '.join(SERIAL_FORMATS)})")
    payload = line_payload(packet)
    if payload is None:
        return b""
    if fmt == "kiss":
        return kiss.encode(payload)
    if framer is None:
        raise SinkError("the ax25 serial format needs the callsigns (--ax25-source)")
    return kiss.encode(framer.frame(payload))


class Sink(Protocol):
    name: str

    def publish(self, packet: JsonLine) -> None: ...

    def close(self, timeout: float = 5.0) -> None: ...

    def info(self) -> str: ...


class StdoutSink:
    """JSON lines to a text stream (standard output by default), flushed per packet."""

    name = "stdout"

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.written = 0
        self.broken = False

    def publish(self, packet: JsonLine) -> None:
        if self.broken:
            return
        try:
            self.stream.write(packet_line(packet))
            self.stream.flush()
            self.written += 1
        except BrokenPipeError:
            self.broken = True
            log.warning("standard output was closed by its reader; no more packets go there")

    def close(self, timeout: float = 5.0) -> None:
        if not self.broken:
            try:
                self.stream.flush()
            except (BrokenPipeError, ValueError):
                pass

    def info(self) -> str:
        return f"stdout {self.written}"

    def counters(self) -> dict:
        return {"written": self.written}


def _default_opener(port: str, baudrate: int) -> Any:
    import serial  # pyserial

    # write_timeout=0: non-blocking writes that return the bytes taken; the sink waits and times out itself
    return serial.serial_for_url(port, baudrate=baudrate, write_timeout=0, timeout=0)


def write_counted(port: Any, data: bytes, timeout: float, give_up: Callable[[], bool] = lambda: False) -> None:
    """Write all of ``data`` to ``port``, counting the bytes each write really took.

    Waits for the port to take more (``select`` on its file descriptor where it has one) and
    raises :class:`WriteFailed` with the bytes written so far when no byte goes out for
    ``timeout`` seconds, when the port fails, or when ``give_up()`` says so.
    """
    fileno = getattr(port, "fileno", None)
    try:
        fd = fileno() if callable(fileno) else None
    except Exception:  # pyserial URL handlers without a descriptor raise here
        fd = None
    done, n = 0, len(data)
    stalled_since = time.monotonic()
    while done < n:
        if give_up():
            raise WriteFailed(done, "stopping: flush time is up")
        if fd is not None:
            try:
                ready = select.select([], [fd], [], 0.05)[1]
            except (OSError, ValueError) as e:
                raise WriteFailed(done, e) from None
            if not ready:
                if time.monotonic() - stalled_since > timeout:
                    raise WriteFailed(done, f"write timeout: no byte taken for {timeout:g} s")
                continue
        try:
            k = port.write(data[done:])
        except Exception as e:  # SerialException, OSError
            raise WriteFailed(done, e) from None
        k = n - done if k is None else int(k)
        if k > 0:
            done += k
            stalled_since = time.monotonic()
        elif time.monotonic() - stalled_since > timeout:
            raise WriteFailed(done, f"write timeout: no byte taken for {timeout:g} s")
        elif fd is None:
            time.sleep(0.01)


class QueuedSink:
    """The bounded queue of a sink that writes from its own thread (serial, MQTT).

    A subclass sets ``_queue`` (a deque), ``_cond``, ``_closing``, ``_deadline``, ``capacity``,
    ``dropped``, ``lost_at_exit``, ``_thread`` and :attr:`label`, and says in :meth:`_in_flight` how
    many items its writer holds outside the queue.  Beyond ``capacity`` items the oldest waiting
    one gives way to the newest, and every drop is counted and logged.
    """

    label = "sink"
    unit = "lines"
    _queue: deque[Any]
    _cond: threading.Condition
    _closing: bool
    _deadline: float
    _thread: threading.Thread
    capacity: int
    dropped: int
    lost_at_exit: int

    def _in_flight(self) -> int:
        raise NotImplementedError

    def _enqueue(self, item: Any) -> None:
        with self._cond:
            if self._closing:
                self.lost_at_exit += 1
                return
            if len(self._queue) + self._in_flight() >= self.capacity:
                self.dropped += 1
                if self._queue:
                    self._queue.popleft()  # the oldest waiting item gives way to the newest
                    self._queue.append(item)
                n = self.dropped
            else:
                self._queue.append(item)
                n = 0
            self._cond.notify_all()
        if n and (n <= 10 or n % 100 == 0):
            log.warning("%s: queue full (%d %s), dropped the oldest; %d dropped so far", self.label,
                        self.capacity, self.unit, n)

    def _stop_thread(self, timeout: float) -> None:
        """Let the writer send what is queued for at most ``timeout`` seconds, then wait for it."""
        with self._cond:
            self._closing = True
            self._deadline = time.monotonic() + max(0.0, timeout)
            self._cond.notify_all()
        self._thread.join(timeout + 2.0)


class SerialSink(QueuedSink):
    """Publish packets on a serial port from a writer thread.

    Args:
        port: device path (``/dev/ttyAMA0``, ``/dev/ttyUSB0``) or any pyserial URL.
        baudrate: line speed.
        fmt: ``"jsonl"`` or ``"kiss"`` (see :func:`encode_packet`).
        capacity: packets that may wait (the one being written included); beyond it the
            oldest waiting packet is dropped and counted in :attr:`dropped`.
        write_timeout: seconds the port may take no byte before it counts as failed.
        backoff_initial, backoff_max: reopen delays, doubling from the first to the second.
        opener: ``opener() -> serial-like`` with ``write`` (returning the bytes taken) and ``close``,
            optionally ``fileno`` (default: pyserial, non-blocking).
        framer: the AX.25 callsigns, for ``fmt="ax25"``.
    """

    name = "serial"
    unit = "packets"

    def __init__(self, port: str, baudrate: int = 115200, fmt: str = "jsonl", capacity: int = 1024,
                 write_timeout: float = 2.0, backoff_initial: float = 0.5, backoff_max: float = 10.0,
                 opener: Callable[[], Any] | None = None, framer: ax25.UiFramer | None = None) -> None:
        if fmt not in SERIAL_FORMATS:
            raise SinkError(f"unknown serial format {fmt!r} (choose from {', '.join(SERIAL_FORMATS)})")
        if fmt == "ax25" and framer is None:
            raise SinkError("the ax25 serial format needs the callsigns (--ax25-source)")
        self.framer = framer
        if capacity < 1:
            raise SinkError(f"serial queue capacity must be at least 1, got {capacity}")
        self.port_name = port
        self.label = f"serial {port}"
        self.fmt = fmt
        self.capacity = int(capacity)
        self.backoff_initial = float(backoff_initial)
        self.backoff_max = float(backoff_max)
        self.write_timeout = float(write_timeout)
        self._opener = opener or (lambda: _default_opener(port, baudrate))
        self._queue: deque[bytes] = deque()
        self._inflight: bytes | None = None
        self._cond = threading.Condition()
        self._closing = False
        self._deadline = float("inf")
        self._port: Any = None
        self._resync = False  # the last failed write left part of a packet on the wire
        self.sent = 0
        self.partial_writes = 0  # packets cut short by a failed write (and sent again whole)
        self.dropped = 0
        self.lost_at_exit = 0
        self.unsendable = 0  # lines the format cannot carry (an AX.25 information field too long)
        self.reconnects = 0
        self.failures = 0
        self.connected = False
        self._down_since: float | None = None
        self._thread = threading.Thread(target=self._run, name="serial-sink", daemon=True)
        self._thread.start()

    # -- producer side (decoder thread) ---------------------------------------
    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._queue) + (self._inflight is not None)

    def publish(self, packet: JsonLine) -> None:
        try:
            data = encode_packet(packet, self.fmt, self.framer)
        except ax25.Ax25Error as e:  # e.g. a message too long for one AX.25 frame
            self.unsendable += 1
            if self.unsendable <= 10 or self.unsendable % 100 == 0:
                log.warning("serial %s: a %s line cannot be sent as %s (%s); %d such lines so far",
                            self.port_name, packet.to_dict().get("class", "packet"), self.fmt, e,
                            self.unsendable)
            return
        if data:  # a line without data (stats) has no binary form
            self.publish_bytes(data)

    def publish_bytes(self, data: bytes) -> None:
        self._enqueue(data)

    def _in_flight(self) -> int:
        return self._inflight is not None

    # -- writer thread -------------------------------------------------------
    def _sleep(self, seconds: float) -> None:
        with self._cond:
            end = min(time.monotonic() + seconds, self._deadline)
            while not (self._closing and time.monotonic() >= self._deadline):
                left = end - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)

    def _close_port(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # a vanished device may fail to close; it is gone anyway
                pass
        self._port = None
        self.connected = False

    def _went_down(self, what: str, err: BaseException | str) -> None:
        self.failures += 1
        if self._down_since is None:
            self._down_since = time.monotonic()
            log.warning("serial %s: %s failed (%s); packets wait in the queue (capacity %d) while "
                        "it is reopened", self.port_name, what, err, self.capacity)
        else:
            log.debug("serial %s: %s failed again (%s)", self.port_name, what, err)

    def _run(self) -> None:
        backoff = self.backoff_initial
        while True:
            with self._cond:
                while not self._closing and self._inflight is None and not self._queue:
                    self._cond.wait()
                if self._closing and (time.monotonic() >= self._deadline
                                      or (self._inflight is None and not self._queue)):
                    break
                if self._inflight is None:
                    self._inflight = self._queue.popleft()
                data = self._inflight
            if self._port is None:
                try:
                    self._port = self._opener()
                    self.connected = True
                    if self._down_since is not None:
                        self.reconnects += 1
                        log.info("serial %s: reopened after %.1f s; %d packets waiting",
                                 self.port_name, time.monotonic() - self._down_since, self.pending)
                except Exception as e:  # SerialException, OSError, ValueError from pyserial
                    self._went_down("open", e)
                    self._sleep(backoff)
                    backoff = min(backoff * 2, self.backoff_max)
                    continue
            give_up = lambda: self._closing and time.monotonic() >= self._deadline  # noqa: E731
            try:
                if self._resync:
                    write_counted(self._port, RESYNC[self.fmt], self.write_timeout, give_up)
                    self._resync = False
                write_counted(self._port, data, self.write_timeout, give_up)
            except WriteFailed as e:
                if e.written:  # part of this packet is on the wire: the consumer must be told to drop it
                    self._resync = True
                    self.partial_writes += 1
                self._close_port()
                self._went_down("write", e.error)
                self._sleep(backoff)
                backoff = min(backoff * 2, self.backoff_max)
                continue
            with self._cond:
                self._inflight = None
                self.sent += 1
            self._down_since = None
            backoff = self.backoff_initial
        with self._cond:
            self.lost_at_exit += len(self._queue) + (self._inflight is not None)
            self._queue.clear()
            self._inflight = None
        self._close_port()

    # -- shutdown ------------------------------------------------------------
    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued for at most ``timeout`` seconds, then stop."""
        self._stop_thread(timeout)
        if self.lost_at_exit:
            log.warning("serial %s: %d packets could not be written before the %.1f s flush limit",
                        self.port_name, self.lost_at_exit, timeout)

    def counters(self) -> dict:
        return {"connected": self.connected, "sent": self.sent, "queued": self.pending, "dropped": self.dropped,
                "lost_at_exit": self.lost_at_exit, "reconnects": self.reconnects, "unsendable": self.unsendable,
                "partial_writes": self.partial_writes}

    def info(self) -> str:
        state = "up" if self.connected else "down"
        return (f"serial {state} sent {self.sent} queued {self.pending} dropped {self.dropped}"
                + (f" lost at exit {self.lost_at_exit}" if self.lost_at_exit else "")
                + (f" reconnects {self.reconnects}" if self.reconnects else ""))
