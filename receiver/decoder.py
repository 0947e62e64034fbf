"""Sync and decoding: from an equalized row signal to verified packets.

1. Candidates: Pearson correlation of the equalized signal with the template of
   the previous packet's trailer followed by the header (the header alone at the
   edge of the source, where the trailer is not in view), at every row; local maxima
   above ``sync_threshold``.
2. Each candidate is decoded: every chip is sampled in the middle of its rows
   (away from the transitions, where equalizers are least sure), Manchester
   decisions give soft bits, the header, the stuffed bits and the trailer are
   checked.
3. A candidate that passes is re-timed to sub-row precision by correlating the
   whole decoded packet's waveform with the signal, then decoded again.
4. It is published when every check passes and the weakest bit's margin is
   above ``min_bit_margin``; of overlapping passing candidates the best wins.
   Packets that do not lie wholly inside the usable rows are never guessed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import exposure
from .equalizers.base import Equalized
from .framing import Framing, bits_to_hex, bits_to_str
from .link import LinkParams
from .types import Packet


@dataclass
class DecodeConfig:
    sync_threshold: float = 0.5  # Pearson correlation with the sync template
    min_bit_margin: float = 0.05  # weakest payload |second chip - first chip| on a 0..1 scale
    max_violations: int = 0  # stuffed-bit, header and trailer checks allowed to fail
    sample_fraction: float = 0.5  # central fraction of each chip that is sampled
    edge_rows: float = 12.0  # header/trailer bits read this close to the source's edge may fail their check
    retime_span: float = 1.0  # +- rows searched when re-timing a packet
    retime_step: float = 0.1


@dataclass
class DecodeResult:
    packets: list[Packet] = field(default_factory=list)
    candidates: int = 0
    rejected: int = 0


def _render(chips: np.ndarray, start: float, rows_per_chip: float, n_rows: int) -> np.ndarray:
    """Chip levels at rows 0..n_rows-1 for chips starting at row ``start`` (the equalizer convention)."""
    return exposure.sample_levels(chips, start, rows_per_chip, np.arange(n_rows, dtype=np.float64))


def _pearson_at_all_lags(x: np.ndarray, tpl: np.ndarray) -> np.ndarray:
    """Pearson correlation of ``tpl`` with every window of ``x`` (valid lags)."""
    n = tpl.size
    if x.size < n:
        return np.zeros(0)
    t = tpl - tpl.mean()
    tn = np.sqrt(np.sum(t * t))
    c = np.correlate(x, t, mode="valid")
    cs = np.cumsum(np.insert(x, 0, 0.0))
    cs2 = np.cumsum(np.insert(x * x, 0, 0.0))
    s = cs[n:] - cs[:-n]
    s2 = cs2[n:] - cs2[:-n]
    var = np.maximum(s2 - s * s / n, 0.0)
    den = np.sqrt(var) * tn
    return np.where(den > 1e-9, c / np.maximum(den, 1e-12), 0.0)


def _local_maxima(r: np.ndarray, threshold: float, radius: int) -> np.ndarray:
    if r.size == 0:
        return np.zeros(0, dtype=int)
    from numpy.lib.stride_tricks import sliding_window_view

    pad = np.pad(r, radius, mode="constant", constant_values=-np.inf)
    win = sliding_window_view(pad, 2 * radius + 1)
    peak = (r >= win.max(axis=1)) & (r >= threshold)
    return np.flatnonzero(peak)


class PacketDecoder:
    def __init__(self, link: LinkParams, framing: Framing, config: DecodeConfig | None = None):
        self.link = link
        self.framing = framing
        self.config = config or DecodeConfig()
        self._header_chips = self.framing.packet_chips(np.zeros(framing.data_bits, np.uint8))[
            : 2 * len(framing.header)
        ]
        self._sync_chips = framing.sync_chips()
        # the payload's line bits: the header and trailer are known, their hard decisions are checked
        # but a weak one (e.g. the trailer at the source's lower edge) does not veto the packet
        h = len(framing.header)
        self._payload = slice(h, h + framing.payload_bits)
        n = self.link.rows_per_chip
        f = self.config.sample_fraction
        self._offsets = np.linspace(0.5 - f / 2, 0.5 + f / 2, 5)  # sample points within a chip, in chips
        # timing offsets tried when a candidate fails at its peak: 0.1 to 0.3 chip either way
        self._nudges = [0.0] + [sgn * k * 0.1 * n for k in (1, 2, 3) for sgn in (1, -1)]

    # -- pieces ------------------------------------------------------------
    def _candidates(self, v: np.ndarray) -> np.ndarray:
        """Fractional rows where a header's first chip may begin."""
        n = self.link.rows_per_chip
        pre = 2 * len(self.framing.trailer) * n
        cands = []
        for chips, lead in ((self._sync_chips, pre), (self._header_chips, 0.0)):
            length = int(np.ceil(len(chips) * n))
            tpl = _render(chips, 0.0, n, length)
            r = _pearson_at_all_lags(v, tpl)
            # the header alone also serves where the trailer before it is out of view (dark rows
            # at the source's edge); its extra candidates cost a decode each and fail the checks
            peaks = _local_maxima(r, self.config.sync_threshold, max(1, int(n)))
            cands.append(peaks + lead)
        return np.unique(np.concatenate(cands))

    def _sample_rows(self, start: float, n_rows: int) -> np.ndarray:
        k = np.arange(self.framing.chips)[:, None] + self._offsets[None, :]
        return np.clip(np.round(start + k * self.link.rows_per_chip).astype(int), 0, n_rows - 1).ravel()

    def _sample_chips(self, v: np.ndarray, start: float) -> np.ndarray:
        n = self.link.rows_per_chip
        k = np.arange(self.framing.chips)[:, None] + self._offsets[None, :]
        pts = start + k * n
        return np.interp(pts, np.arange(v.size), v).mean(axis=1)

    def _checks(self, line_bits: np.ndarray, forgiven: np.ndarray | None = None) -> tuple[int, np.ndarray]:
        """Failed checks (header, stuffed and trailer bits) and the de-stuffed data.

        ``forgiven`` marks line bits whose known value need not be met: header or
        trailer bits read at the source's edge, where equalizers see only half the
        rows they need.  Stuffed bits are always checked.
        """
        fr = self.framing
        head, payload, trail = fr.split_line_bits(line_bits)
        des = fr.destuff(payload)
        known = np.concatenate([head != fr.header_bits, np.zeros(payload.size, bool), trail != fr.trailer_bits])
        if forgiven is not None:
            known &= ~forgiven
        return int(known.sum() + len(des.violations)), des.data

    def _edge_bits(self, start: float, lit: tuple[float, float] | None) -> np.ndarray | None:
        if lit is None:
            return None
        n = self.link.rows_per_chip
        e = self.config.edge_rows
        first = start + 2 * np.arange(self.framing.line_bits) * n  # first row of each line bit
        near = (first < lit[0] + e) | (first + 2 * n > lit[1] - e)
        near[self._payload] = False
        return near

    def _decode_at(
        self, v: np.ndarray, start: float, lit: tuple[float, float] | None = None
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        chips = self._sample_chips(v, start)
        soft = chips[1::2] - chips[0::2]
        bits = (soft > 0).astype(np.uint8)
        fails, data = self._checks(bits, self._edge_bits(start, lit))
        return fails, data, soft, bits

    def _retime(self, v: np.ndarray, start: float, bits: np.ndarray) -> float:
        cfg = self.config
        n = self.link.rows_per_chip
        chips = self.framing.packet_chips(self.framing.destuff(self.framing.split_line_bits(bits)[1]).data)
        lo = int(max(0, np.floor(start - cfg.retime_span - 1)))
        hi = int(min(v.size, np.ceil(start + len(chips) * n + cfg.retime_span + 1)))
        seg = v[lo:hi]
        best, best_r = start, -np.inf
        for d in np.arange(-cfg.retime_span, cfg.retime_span + 1e-9, cfg.retime_step):
            tpl = _render(chips, start + d - lo, n, hi - lo)
            r = np.corrcoef(seg, tpl)[0, 1] if np.std(tpl) > 0 and np.std(seg) > 0 else -1.0
            if r > best_r:
                best, best_r = start + d, r
        return float(best)

    def _passes(self, soft: np.ndarray, fails: int) -> bool:
        return fails <= self.config.max_violations and float(np.min(np.abs(soft[self._payload]))) >= self.config.min_bit_margin

    def _best_decode(self, v, start, lit, inside):
        """Decode a candidate: at its sync peak, else at small timing offsets (a noisy peak can sit
        a row or two off); a passing decode is re-timed on the whole packet and kept if it still passes."""
        for d in self._nudges:
            s0 = start + d
            if not inside(s0):
                continue
            fails, data, soft, bits = self._decode_at(v, s0, lit)
            if self._passes(soft, fails):
                break
        else:
            return None
        s1 = self._retime(v, s0, bits)
        if inside(s1):
            f1, d1, soft1, b1 = self._decode_at(v, s1, lit)
            if self._passes(soft1, f1) and np.mean(np.abs(soft1)) >= np.mean(np.abs(soft)) - 1e-9:
                return s1, f1, d1, soft1, b1
        return s0, fails, data, soft, bits

    # -- the stage ---------------------------------------------------------
    def decode(
        self,
        eq: Equalized,
        row0: int,
        frame_index: int,
        timestamp_ns: int | None = None,
        lit: tuple[float, float] | None = None,
    ) -> DecodeResult:
        """Packets in one equalized ROI; ``lit``: the source's rows within it, if known."""
        cfg = self.config
        v = np.asarray(eq.values, dtype=np.float64)
        valid = np.asarray(eq.valid, dtype=bool) & np.isfinite(v)
        if not valid.any():
            return DecodeResult()
        v = np.where(valid, v, 0.5)
        n = self.link.rows_per_chip
        span = self.framing.chips * n
        res = DecodeResult()
        accepted: list[tuple[float, float, Packet]] = []
        bad_cum = np.cumsum(np.insert(~valid, 0, False))
        first_pt = self._offsets[0] * n  # where, after a packet's start, its first sample lies
        last_pt = (self.framing.chips - 1 + self._offsets[-1]) * n

        def inside(start: float) -> bool:  # every chip is read from rows of the ROI
            return start + first_pt >= 0 and start + last_pt <= v.size - 1

        for start in self._candidates(v):
            if not inside(start):
                continue  # straddles the ROI's edge: not guessed
            a, b = int(max(0, np.floor(start))), int(min(v.size, np.ceil(start + span)))
            if bad_cum[b] - bad_cum[a] > 0 and not valid[self._sample_rows(start, v.size)].all():
                continue  # a chip would be read from rows the equalizer marked unusable
            res.candidates += 1
            found = self._best_decode(v, start, lit, inside)
            if found is None:
                res.rejected += 1
                continue
            start, fails, data, soft, bits = found
            score = float(np.clip(np.mean(np.abs(soft)), 0.0, 1.0))
            row = row0 + start
            pkt = Packet(
                frame=frame_index,
                row=int(round(row)),
                data_bits=bits_to_str(data),
                data_hex=bits_to_hex(data),
                timestamp_ns=timestamp_ns,
                score=score,
                row_exact=float(row),
            )
            accepted.append((start, score, pkt))
        # overlapping passing candidates: keep the best-scoring one
        accepted.sort(key=lambda t: -t[1])
        kept: list[tuple[float, float, Packet]] = []
        for start, score, pkt in accepted:
            if all(abs(start - s) >= span / 2 for s, _, _ in kept):
                kept.append((start, score, pkt))
            else:
                res.rejected += 1
        kept.sort(key=lambda t: t[0])
        res.packets = [p for _, _, p in kept]
        return res
