"""KISS framing (the TNC "keep it simple, stupid" protocol) for the serial sink.

A frame is ``FEND, command, escaped payload, FEND``.  Command byte ``0x00`` is a data
frame on port 0.  Inside the payload ``FEND`` becomes ``FESC TFEND`` and ``FESC``
becomes ``FESC TFESC``.  :class:`KissDecoder` is the streaming inverse, for consumers
and tests.
"""

from __future__ import annotations

FEND = 0xC0
FESC = 0xDB
TFEND = 0xDC
TFESC = 0xDD
DATA_FRAME = 0x00  # command byte: port 0, data frame

_ESCAPES = {FEND: bytes((FESC, TFEND)), FESC: bytes((FESC, TFESC))}


class KissError(ValueError):
    """Raised for a malformed KISS frame."""


def escape(payload: bytes) -> bytes:
    return b"".join(_ESCAPES.get(b, bytes((b,))) for b in payload)


def encode(payload: bytes, port: int = 0) -> bytes:
    """One KISS data frame carrying ``payload`` on ``port`` (0..15)."""
    if not 0 <= port <= 15:
        raise KissError(f"KISS port must be 0..15, got {port}")
    command = (port << 4) | DATA_FRAME
    return bytes((FEND,)) + escape(bytes((command,)) + bytes(payload)) + bytes((FEND,))


def unescape(data: bytes) -> bytes:
    out = bytearray()
    it = iter(data)
    for b in it:
        if b == FESC:
            nxt = next(it, None)
            if nxt == TFEND:
                out.append(FEND)
            elif nxt == TFESC:
                out.append(FESC)
            else:
                raise KissError(f"FESC followed by {nxt!r}, expected TFEND or TFESC")
        elif b == FEND:
            raise KissError("unescaped FEND inside a frame")
        else:
            out.append(b)
    return bytes(out)


class KissDecoder:
    """Feed bytes as they arrive; get back ``(port, command, payload)`` of each whole frame.

    Empty frames (``FEND FEND``, used as fillers) are skipped; a malformed frame is
    counted in :attr:`errors` and dropped.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._in_frame = False
        self.errors = 0

    def feed(self, data: bytes) -> list[tuple[int, int, bytes]]:
        frames = []
        for b in data:
            if b == FEND:
                if self._in_frame and self._buf:
                    try:
                        raw = unescape(bytes(self._buf))
                        frames.append((raw[0] >> 4, raw[0] & 0x0F, raw[1:]))
                    except KissError:
                        self.errors += 1
                self._buf.clear()
                self._in_frame = True
            elif self._in_frame:
                self._buf.append(b)
        return frames
