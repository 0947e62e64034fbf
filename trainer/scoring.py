"""BER scoring of decoded packets against ``truth.json`` (SPEC section 1).

BER counts the data bits of the packets that should have been decoded (those
in the truth).  A truth packet with no decoded packet near its row counts every
one of its data bits as half an error, so dropping hard packets never improves
the figure.  Decoded packets that match no truth packet are counted apart
(false packets); they do not enter the BER.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Score:
    bits: int = 0  # data bits of the truth packets
    errors: float = 0.0  # bit errors, half a bit for each bit of a missed packet
    packets: int = 0  # truth packets
    decoded: int = 0  # truth packets matched by a decoded packet
    missed: int = 0
    false_packets: int = 0  # decoded packets that match no truth packet and carry no transmitted payload
    extra_packets: int = 0  # unlisted but correct: a transmitted payload, e.g. a packet at the lit edge
    packet_errors: int = 0  # matched packets with at least one wrong bit

    @property
    def ber(self) -> float:
        return self.errors / self.bits if self.bits else float("nan")

    @property
    def ber_upper95(self) -> float:
        """95 % upper bound on the BER when no error was seen (rule of three), else the BER."""
        if not self.bits:
            return float("nan")
        return 3.0 / self.bits if self.errors == 0 else self.ber

    def describe(self) -> str:
        if self.errors == 0:
            return f"0 / {self.bits:,} bits (< {self.ber_upper95:.1e} at 95 %)"
        return f"{self.errors:g} / {self.bits:,} bits = {self.ber:.2e}"

    def __add__(self, other: "Score") -> "Score":
        return Score(*(getattr(self, f) + getattr(other, f) for f in self.__dataclass_fields__))


def score_packets(
    truth: list[dict],
    decoded: list[dict],
    row_tolerance: float = 10.0,
    payloads: set[str] | None = None,
) -> Score:
    """Match decoded packets to truth packets (same frame, row within ``row_tolerance``).

    ``payloads``: the transmitter's payloads (default: those of the truth); an unmatched
    decoded packet carrying one of them is counted as an extra packet, not a false one.
    """
    s = Score()
    by_frame: dict[int, list[dict]] = {}
    for d in decoded:
        by_frame.setdefault(int(d["frame"]), []).append(d)
    used: set[int] = set()
    for t in truth:
        bits = t["data_bits"]
        s.packets += 1
        s.bits += len(bits)
        cands = [
            d for d in by_frame.get(int(t["frame"]), [])
            if id(d) not in used and abs(float(d.get("row_exact", d["row"])) - float(t["row"])) <= row_tolerance
        ]
        if not cands:
            s.missed += 1
            s.errors += 0.5 * len(bits)
            continue
        best = min(cands, key=lambda d: abs(float(d.get("row_exact", d["row"])) - float(t["row"])))
        used.add(id(best))
        s.decoded += 1
        got = best["data_bits"]
        if len(got) != len(bits):
            errs = len(bits)
        else:
            errs = sum(a != b for a, b in zip(got, bits))
        s.errors += errs
        s.packet_errors += errs > 0
    known = payloads if payloads is not None else {t["data_bits"] for t in truth}
    for d in decoded:
        if id(d) not in used:
            if d["data_bits"] in known:
                s.extra_packets += 1
            else:
                s.false_packets += 1
    return s
