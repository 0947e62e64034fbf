"""The paper's packet framing with bit stuffing (docs/spec.md section 1).

A packet is ``header + stuffed(data) + trailer``.  In the stuffed payload one
stuffed bit follows every ``stuff_every`` data bits and is the complement of the
bit before it, so no run of equal bits in the payload can be longer than
``stuff_every + 1`` and the all-ones header never appears inside a payload.
Every stuffed bit is also a free parity check: :func:`Framing.destuff` reports
each one that is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from receiver.phy import manchester


class FramingError(ValueError):
    """Raised for a framing description that cannot work."""


def _bits_from_str(text: str, what: str) -> np.ndarray:
    if not isinstance(text, str) or any(ch not in "01" for ch in text):
        raise FramingError(f"{what} must be a string of 0 and 1, got {text!r}")
    return np.frombuffer(text.encode(), dtype=np.uint8) - ord("0")


def bits_to_str(bits: np.ndarray) -> str:
    """Bits (any true value is 1) as a string of 0 and 1."""
    return ((np.asarray(bits).ravel() != 0).astype(np.uint8) + ord("0")).tobytes().decode("ascii")


def bits_to_hex(bits: np.ndarray) -> str:
    """Bits (MSB first) to hex, zero-padded on the right to whole bytes."""
    b = np.asarray(bits, dtype=np.uint8).ravel()
    pad = (-b.size) % 8
    if pad:
        b = np.concatenate([b, np.zeros(pad, dtype=np.uint8)])
    return np.packbits(b).tobytes().hex()


@dataclass(frozen=True)
class Destuffed:
    """Result of de-stuffing: the data bits and where the checks failed."""

    data: np.ndarray
    violations: tuple[int, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return not self.violations


@dataclass(frozen=True)
class Framing:
    header: str = "11111"
    data_bits: int = 42
    stuff_every: int = 3
    trailer: str = "0"
    manchester_convention: str = "ieee802.3"

    def __post_init__(self) -> None:
        h = _bits_from_str(self.header, "header")
        _bits_from_str(self.trailer, "trailer")
        if h.size == 0:
            raise FramingError("header must not be empty")
        if not isinstance(self.data_bits, int) or self.data_bits <= 0:
            raise FramingError(f"data_bits must be a positive integer, got {self.data_bits!r}")
        if not isinstance(self.stuff_every, int) or self.stuff_every < 0:
            raise FramingError(f"stuff_every must be a non-negative integer, got {self.stuff_every!r}")
        if self.manchester_convention != "ieee802.3":
            raise FramingError(
                f"manchester convention {self.manchester_convention!r} is not supported (only 'ieee802.3')"
            )

    # -- sizes -------------------------------------------------------------
    @property
    def n_stuffed(self) -> int:
        return self.data_bits // self.stuff_every if self.stuff_every else 0

    @property
    def payload_bits(self) -> int:
        return self.data_bits + self.n_stuffed

    @property
    def line_bits(self) -> int:
        return len(self.header) + self.payload_bits + len(self.trailer)

    @property
    def chips(self) -> int:
        return 2 * self.line_bits

    @property
    def header_bits(self) -> np.ndarray:
        return _bits_from_str(self.header, "header")

    @property
    def trailer_bits(self) -> np.ndarray:
        return _bits_from_str(self.trailer, "trailer")

    @property
    def stuffed_positions(self) -> np.ndarray:
        """Indices, within the payload, of the stuffed bits."""
        k = self.stuff_every
        return np.arange(1, self.n_stuffed + 1) * (k + 1) - 1 if k else np.zeros(0, dtype=int)

    # -- stuffing ----------------------------------------------------------
    def stuff(self, data: np.ndarray) -> np.ndarray:
        d = np.asarray(data, dtype=np.uint8).ravel()
        if d.size != self.data_bits:
            raise FramingError(f"expected {self.data_bits} data bits, got {d.size}")
        if self.n_stuffed == 0:
            return d.copy()
        k = self.stuff_every
        out = np.empty(self.payload_bits, dtype=np.uint8)
        pos = self.stuffed_positions
        mask = np.ones(self.payload_bits, dtype=bool)
        mask[pos] = False
        out[mask] = d
        out[pos] = 1 - d[np.arange(1, self.n_stuffed + 1) * k - 1]
        return out

    def destuff(self, payload: np.ndarray) -> Destuffed:
        p = np.asarray(payload, dtype=np.uint8).ravel()
        if p.size != self.payload_bits:
            raise FramingError(f"expected {self.payload_bits} payload bits, got {p.size}")
        pos = self.stuffed_positions
        mask = np.ones(p.size, dtype=bool)
        mask[pos] = False
        bad = np.flatnonzero(p[pos] == p[pos - 1]) if pos.size else np.zeros(0, dtype=int)
        return Destuffed(p[mask].copy(), tuple(int(pos[i]) for i in bad))

    # -- whole packets -----------------------------------------------------
    def packet_bits(self, data: np.ndarray) -> np.ndarray:
        return np.concatenate([self.header_bits, self.stuff(data), self.trailer_bits])

    def packet_chips(self, data: np.ndarray) -> np.ndarray:
        return manchester.encode(self.packet_bits(data))

    def sync_chips(self) -> np.ndarray:
        """Chips that announce a packet: the previous packet's trailer, then the header.

        Packets are sent back to back, so every header is preceded by a trailer.
        """
        return manchester.encode(np.concatenate([self.trailer_bits, self.header_bits]))

    def split_line_bits(self, line_bits: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        b = np.asarray(line_bits, dtype=np.uint8).ravel()
        if b.size != self.line_bits:
            raise FramingError(f"expected {self.line_bits} line bits, got {b.size}")
        h = len(self.header)
        return b[:h], b[h : h + self.payload_bits], b[h + self.payload_bits :]

    def to_dict(self) -> dict:
        return {
            "header": self.header,
            "data_bits": self.data_bits,
            "stuff_every": self.stuff_every,
            "trailer": self.trailer,
            "manchester": self.manchester_convention,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Framing":
        if not isinstance(d, dict):
            raise FramingError(f"framing must be an object, got {d!r}")
        known = {"header", "data_bits", "stuff_every", "trailer", "manchester"}
        kw = {k: d[k] for k in known & d.keys()}
        if "manchester" in kw:
            kw["manchester_convention"] = kw.pop("manchester")
        return cls(**kw)
