"""BER scoring of decoded packets against ``truth.json`` (docs/spec.md section 1).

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


def clopper_pearson(errors: float, bits: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval for the BER after ``errors`` in ``bits``.

    A fractional error count (missed packets count half bits) is rounded up, which widens
    the interval's upper end.  Pure numpy: the binomial CDF in log space, inverted by bisection.
    """
    import math

    import numpy as np

    n = int(bits)
    if n <= 0:
        return float("nan"), float("nan")
    k = min(int(math.ceil(errors - 1e-9)), n)
    alpha = 1.0 - confidence
    i = np.arange(1, n + 1, dtype=np.float64)
    log_c = np.concatenate([[0.0], np.cumsum(np.log((n - i + 1) / i))])  # log C(n, i), i = 0..n

    def cdf(kk: int, p: float) -> float:  # P(X <= kk)
        if p <= 0.0:
            return 1.0
        if p >= 1.0:
            return 0.0 if kk < n else 1.0
        j = np.arange(kk + 1)
        lp = log_c[: kk + 1] + j * math.log(p) + (n - j) * math.log1p(-p)
        m = lp.max()
        return float(min(1.0, math.exp(m) * np.exp(lp - m).sum()))

    def solve(f, target: float) -> float:  # f decreasing in p
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if f(mid) > target:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    upper = 1.0 if k >= n else solve(lambda p: cdf(k, p), alpha / 2)
    lower = 0.0 if k == 0 else solve(lambda p: cdf(k - 1, p), 1.0 - alpha / 2)
    return lower, upper


def packet_lines(text: str, where: str = "<stream>") -> list[dict]:
    """The packet lines of a JSON-lines stream (docs/spec.md section 3): blank lines are skipped, and so is
    every line whose ``class`` is not "packet" (a message, a stats line)."""
    import json

    out = []
    for n, line in enumerate(text.splitlines(), 1):
        if line.strip():
            try:
                d = json.loads(line)
            except ValueError as e:
                raise ValueError(f"{where}:{n}: not a JSON line ({e})") from None
            if d.get("class", "packet") == "packet":
                out.append(d)
    return out


def read_jsonl(path) -> list[dict]:
    """Decoded packets from a JSON-lines file (docs/spec.md section 3), other classes of line skipped."""
    from pathlib import Path

    return packet_lines(Path(path).read_text(), str(path))


def score_files(truth_path, decoded_path, row_tolerance: float = 10.0) -> Score:
    """Score a decoded JSON-lines file against a ``truth.json`` (or a capture directory holding one)."""
    import json
    from pathlib import Path

    t = Path(truth_path)
    if t.is_dir():
        t = t / "truth.json"
    truth = json.loads(t.read_text())
    payloads = set(truth["payloads"]) if isinstance(truth.get("payloads"), list) else None
    return score_packets(truth["packets"], read_jsonl(decoded_path), row_tolerance, payloads)
