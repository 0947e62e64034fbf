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

from . import exposure, manchester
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
        self._header_chips = manchester.encode(framing.header_bits)
        self._sync_chips = framing.sync_chips()
        # sync templates, rendered once: (trailer + header, rows before the header), (header alone, 0)
        n_rows = self.link.rows_per_chip
        self._templates = [
            (_render(chips, 0.0, n_rows, int(np.ceil(len(chips) * n_rows))), lead)
            for chips, lead in ((self._sync_chips, 2 * len(framing.trailer) * n_rows), (self._header_chips, 0.0))
        ]
        # the payload's line bits: the header and trailer are known, their hard decisions are checked
        # but a weak one (e.g. the trailer at the source's lower edge) does not veto the packet
        h = len(framing.header)
        self._payload = slice(h, h + framing.payload_bits)
        n = self.link.rows_per_chip
        f = self.config.sample_fraction
        self._offsets = np.linspace(0.5 - f / 2, 0.5 + f / 2, 5)  # sample points within a chip, in chips
        self._chip_grid = np.arange(framing.chips)[:, None] + self._offsets[None, :]  # (chips, 5), in chips
        # timing offsets tried when a candidate fails at its peak: 0.1 to 0.3 chip either way
        self._nudges = np.array([0.0] + [sgn * k * 0.1 * n for k in (1, 2, 3) for sgn in (1, -1)])

    # -- pieces ------------------------------------------------------------
    def _candidates(self, v: np.ndarray) -> np.ndarray:
        """Fractional rows where a header's first chip may begin."""
        n = self.link.rows_per_chip
        cands = []
        for tpl, lead in self._templates:
            r = _pearson_at_all_lags(v, tpl)
            # the header alone also serves where the trailer before it is out of view (dark rows
            # at the source's edge); its extra candidates cost a decode each and fail the checks
            peaks = _local_maxima(r, self.config.sync_threshold, max(1, int(n)))
            cands.append(peaks + lead)
        return np.unique(np.concatenate(cands))

    def _sample_rows(self, start: float, n_rows: int) -> np.ndarray:
        return np.clip(np.round(start + self._chip_grid * self.link.rows_per_chip).astype(int), 0, n_rows - 1).ravel()

    def _decode_batch(
        self, v: np.ndarray, starts: np.ndarray, lit: tuple[float, float] | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Failed checks (K,) and soft line bits (K, line_bits) of packets starting at each of ``starts``.

        Each chip is the mean of its sample points; soft bit = second chip - first.
        Checks: the header and trailer bits against their known values, and every
        stuffed bit against the bit before it.  Header or trailer bits read within
        ``edge_rows`` of the source's edge (``lit``) are forgiven: equalizers see only
        half the rows they need there.  Stuffed bits are always checked.
        """
        fr = self.framing
        n = self.link.rows_per_chip
        starts = np.asarray(starts, dtype=np.float64).reshape(-1)
        pts = starts[:, None, None] + self._chip_grid[None] * n
        chips = np.interp(pts, np.arange(v.size), v).mean(axis=2)
        soft = chips[:, 1::2] - chips[:, 0::2]
        bits = soft > 0
        h, p = len(fr.header), fr.payload_bits
        known = np.zeros(bits.shape, dtype=bool)
        known[:, :h] = bits[:, :h] != fr.header_bits.astype(bool)
        known[:, h + p :] = bits[:, h + p :] != fr.trailer_bits.astype(bool)
        if lit is not None:
            e = self.config.edge_rows
            first = starts[:, None] + 2 * n * np.arange(fr.line_bits)[None, :]  # first row of each line bit
            near = (first < lit[0] + e) | (first + 2 * n > lit[1] - e)
            near[:, self._payload] = False
            known &= ~near
        pos = fr.stuffed_positions
        payload = bits[:, h : h + p]
        stuffed_bad = payload[:, pos] == payload[:, pos - 1]
        return known.sum(axis=1) + stuffed_bad.sum(axis=1), soft

    def _passing(self, fails: np.ndarray, soft: np.ndarray) -> np.ndarray:
        margin = np.abs(soft[..., self._payload]).min(axis=-1)
        return (fails <= self.config.max_violations) & (margin >= self.config.min_bit_margin)

    def _data(self, soft: np.ndarray) -> np.ndarray:
        bits = (soft > 0).astype(np.uint8)
        return self.framing.destuff(bits[self._payload]).data

    def _retime(self, v: np.ndarray, start: float, soft: np.ndarray) -> float:
        """Sub-row start of a decoded packet: best correlation of its whole waveform with the signal."""
        cfg = self.config
        n = self.link.rows_per_chip
        chips = self.framing.packet_chips(self._data(soft))
        lo = int(max(0, np.floor(start - cfg.retime_span - 1)))
        hi = int(min(v.size, np.ceil(start + len(chips) * n + cfg.retime_span + 1)))
        seg = v[lo:hi] - v[lo:hi].mean()
        shifts = np.arange(-cfg.retime_span, cfg.retime_span + 1e-9, cfg.retime_step)
        # every shifted template at once: rows relative to the packet's start, (shifts, rows)
        rel = np.arange(hi - lo, dtype=np.float64)[None, :] - (start + shifts - lo)[:, None]
        tpl = exposure.sample_levels(chips, 0.0, n, rel)
        tpl -= tpl.mean(axis=1, keepdims=True)
        den = np.sqrt((tpl * tpl).sum(axis=1) * float(seg @ seg))
        r = np.where(den > 0, tpl @ seg / np.maximum(den, 1e-300), -1.0)
        return float(start + shifts[int(np.argmax(r))])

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

        cands = []
        for start in self._candidates(v):
            if not inside(start):
                continue  # straddles the ROI's edge: not guessed
            a, b = int(max(0, np.floor(start))), int(min(v.size, np.ceil(start + span)))
            if bad_cum[b] - bad_cum[a] > 0 and not valid[self._sample_rows(start, v.size)].all():
                continue  # a chip would be read from rows the equalizer marked unusable
            cands.append(start)
        res.candidates = len(cands)
        if cands:
            # every candidate at its sync peak and at small timing offsets (a noisy peak can sit a
            # row or two off), all decoded in one batch; the first offset that passes wins
            trial = np.asarray(cands)[:, None] + self._nudges[None, :]
            fails, soft = self._decode_batch(v, trial.ravel(), lit)
            ok = self._passing(fails, soft).reshape(trial.shape)
            ok &= (trial + first_pt >= 0) & (trial + last_pt <= v.size - 1)
            soft = soft.reshape(trial.shape + soft.shape[-1:])
            for k in range(len(cands)):
                j = np.flatnonzero(ok[k])
                if j.size == 0:
                    res.rejected += 1
                    continue
                start, sf = float(trial[k, j[0]]), soft[k, j[0]]
                # re-time on the whole decoded packet; keep it only if it still passes, no worse
                s1 = self._retime(v, start, sf)
                if inside(s1):
                    f1, sf1 = self._decode_batch(v, [s1], lit)
                    if self._passing(f1, sf1)[0] and np.mean(np.abs(sf1[0])) >= np.mean(np.abs(sf)) - 1e-9:
                        start, sf = s1, sf1[0]
                data = self._data(sf)
                score = float(np.clip(np.mean(np.abs(sf)), 0.0, 1.0))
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
