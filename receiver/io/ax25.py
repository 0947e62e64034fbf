"""AX.25 UI frames, so that the serial sink's KISS stream is what packet-radio software expects.

A raw KISS frame of occ-rx (``--serial-format kiss``) carries only the packet's data bytes;
direwolf's ``kissutil``, Linux's ``kissattach`` and APRS clients want an AX.25 frame inside the
KISS frame.  ``--serial-format ax25`` wraps the same bytes in an AX.25 v2 UI frame (AX.25 2.2,
section 3 and 6): destination and source address (callsigns from the config), no digipeaters,
control ``0x03`` (UI), PID ``0xF0`` (no layer 3), then the information field.  KISS carries no
FCS, so none is added.

Address field: six characters, upper case letters and digits padded with spaces, each shifted left
one bit, then the SSID byte ``CRRSSID0``: C is 1 in the destination and 0 in the source (a
command frame), RR are the reserved bits (1), and bit 0 marks the last address.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

UI_CONTROL = 0x03
PID_NO_LAYER3 = 0xF0
MAX_INFO = 256  # AX.25's default N1; longer information fields are refused

_CALL = re.compile(r"^([A-Z0-9]{1,6})(?:-(\d{1,2}))?$")


class Ax25Error(ValueError):
    """A bad callsign or a frame that is not an AX.25 UI frame."""


@dataclass(frozen=True)
class Address:
    call: str
    ssid: int = 0

    @classmethod
    def parse(cls, text: str, what: str = "callsign") -> "Address":
        """``N0CALL`` or ``N0CALL-7`` (letters and digits, at most 6; SSID 0..15)."""
        m = _CALL.match(str(text).strip().upper())
        if not m or (m.group(2) is not None and int(m.group(2)) > 15):
            raise Ax25Error(f"{what} {text!r} is not a callsign (1-6 letters or digits, "
                            f"optionally -SSID with SSID 0..15, e.g. N0CALL-1)")
        return cls(m.group(1), int(m.group(2) or 0))

    def encode(self, *, command_bit: bool, last: bool) -> bytes:
        ssid = 0x60 | (self.ssid << 1) | (0x80 if command_bit else 0) | (1 if last else 0)
        return bytes(ord(c) << 1 for c in self.call.ljust(6)) + bytes((ssid,))

    @classmethod
    def decode(cls, raw: bytes) -> "Address":
        call = "".join(chr(b >> 1) for b in raw[:6]).rstrip()
        return cls(call, (raw[6] >> 1) & 0x0F)

    def __str__(self) -> str:
        return self.call if self.ssid == 0 else f"{self.call}-{self.ssid}"


@dataclass(frozen=True)
class UiFramer:
    """Builds the UI frames of one receiver: ``UiFramer.parse("N0CALL-1", "OCCRX").frame(info)``."""

    source: Address
    destination: Address

    @classmethod
    def parse(cls, source: str | None, destination: str) -> "UiFramer":
        if not source:
            raise Ax25Error("the ax25 serial format needs a source callsign (--ax25-source, e.g. N0CALL-1)")
        return cls(Address.parse(source, "ax25-source"), Address.parse(destination, "ax25-dest"))

    def frame(self, info: bytes) -> bytes:
        info = bytes(info)
        if len(info) > MAX_INFO:
            raise Ax25Error(f"AX.25 information field of {len(info)} bytes exceeds {MAX_INFO}")
        return (self.destination.encode(command_bit=True, last=False)
                + self.source.encode(command_bit=False, last=True)
                + bytes((UI_CONTROL, PID_NO_LAYER3)) + info)


def decode_ui(frame: bytes) -> tuple[Address, Address, bytes]:
    """``(destination, source, info)`` of a UI frame without digipeaters (the inverse of
    :meth:`UiFramer.frame`)."""
    if len(frame) < 16:
        raise Ax25Error(f"AX.25 frame of {len(frame)} bytes is shorter than a UI frame's 16")
    if frame[13] & 1 == 0:
        raise Ax25Error("AX.25 frame has digipeater addresses (not written by occ-rx)")
    if frame[14] != UI_CONTROL or frame[15] != PID_NO_LAYER3:
        raise Ax25Error(f"not a UI frame with PID F0 (control {frame[14]:#04x}, PID {frame[15]:#04x})")
    return Address.decode(frame[0:7]), Address.decode(frame[7:14]), bytes(frame[16:])
