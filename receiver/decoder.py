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

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from receiver.phy import exposure, manchester
from receiver.equalizers.base import Equalized
from receiver.phy.framing import Framing, bits_to_hex, bits_to_str
from receiver.phy.link import LinkParams
from receiver.types import Packet, proven_finite


@dataclass
class DecodeConfig:
    sync_threshold: float = 0.5  # Pearson correlation with the sync template
    min_bit_margin: float = 0.05  # weakest payload |second chip - first chip| on a 0..1 scale
    max_violations: int = 0  # stuffed-bit, header and trailer checks allowed to fail
    sample_fraction: float = 0.5  # central fraction of each chip that is sampled
    edge_rows: float = 12.0  # header/trailer bits read this close to the source's edge may fail their check
    retime_span: float = 1.0  # +- rows searched when re-timing a packet
    retime_step: float = 0.1
    # look for the header alone (besides trailer + header) everywhere, or only near the source's top
    # edge, where the trailer before it is out of view (packets follow each other back to back);
    # None: as the equalizer says (``Equalized.sync_on_header_alone``; the CAEs: near the edge only)
    header_only_everywhere: bool | None = None
    # correlate the sync templates at every lag and decode every candidate in full, without the
    # header pre-check: slower, and the same packets (the reference the fast paths are tested against)
    exhaustive: bool = False


@dataclass
class DecodeResult:
    packets: list[Packet] = field(default_factory=list)
    candidates: int = 0
    rejected: int = 0

    def score(self) -> float:
        """The packets' scores summed: how many packets, and how clearly each decoded."""
        return float(sum(p.score for p in self.packets))


def _render(chips: np.ndarray, start: float, rows_per_chip: float, n_rows: int) -> np.ndarray:
    """Chip levels at rows 0..n_rows-1 for chips starting at row ``start`` (the equalizer convention)."""
    return exposure.sample_levels(chips, start, rows_per_chip, np.arange(n_rows, dtype=np.float64))


def _centred(tpl: np.ndarray) -> tuple[np.ndarray, float]:
    """A template less its mean, and that difference's norm (what the correlation divides by)."""
    t = tpl - tpl.mean()
    return t, float(np.sqrt(t @ t))


def _pearson_at_all_lags(x: np.ndarray, tpl: np.ndarray, sums: tuple[np.ndarray, np.ndarray] | None = None,
                         centred: tuple[np.ndarray, float] | None = None) -> np.ndarray:
    """Pearson correlation of ``tpl`` with every window of ``x`` (valid lags).

    ``sums``: the running sums of ``x`` and ``x**2`` (:func:`_running_sums`), shared
    between the templates of one signal; ``centred``: :func:`_centred` of ``tpl``, made once.
    """
    n = tpl.size
    if x.size < n:
        return np.zeros(0)
    t, tn = centred if centred is not None else _centred(tpl)
    c = np.correlate(x, t, mode="valid")
    cs, cs2 = sums if sums is not None else _running_sums(x)
    s = cs[n:] - cs[:-n]
    den = cs2[n:] - cs2[:-n]
    den -= s * s / n  # n x the window's variance
    np.maximum(den, 0.0, out=den)
    np.sqrt(den, out=den)
    den *= tn
    r = np.zeros(c.shape, c.dtype)
    np.divide(c, den, out=r, where=den > 1e-9)
    return r


def _running_sums(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cs = np.empty(x.size + 1)
    cs2 = np.empty(x.size + 1)
    cs[0] = cs2[0] = 0.0
    # np.cumsum's own ufunc, without its Python-level wrapper (the same sums; half the time on 1,000 rows)
    np.add.accumulate(x, out=cs[1:])
    np.add.accumulate(x * x, out=cs2[1:])
    return cs, cs2


def _mean_abs(x: np.ndarray) -> float:
    """``float(np.mean(np.abs(x)))`` of a 1-D array, the same value, without numpy's Python-level wrapper."""
    return float(np.add.reduce(np.abs(x)) / x.size)


def _steps(v: np.ndarray) -> np.ndarray:
    """``v[i + 1] - v[i]`` at every row, 0 at the last: the slope the linear interpolation reads between rows."""
    step = np.empty_like(v)
    np.subtract(v[1:], v[:-1], out=step[:-1])
    step[-1] = 0.0
    return step


def _local_maxima(r: np.ndarray, threshold: float, radius: int) -> np.ndarray:
    """Lags where ``r`` reaches ``threshold`` and is the largest within ``radius`` either side."""
    above = r >= threshold
    if not above.any():  # often so for the header alone, whose few lags lie at the source's top
        return np.zeros(0, np.intp)
    # the largest value within radius either side (rows past the ends do not count): OpenCV's running max
    peak = cv2.dilate(r.reshape(1, -1), _max_kernel(radius)).reshape(-1)
    return (above & (r >= peak)).nonzero()[0]


@functools.lru_cache(maxsize=8)
def _max_kernel(radius: int) -> np.ndarray:
    return np.ones((1, 2 * radius + 1), np.uint8)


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
        self._centred = [_centred(tpl) for tpl, _ in self._templates]
        # the payload's line bits: the header and trailer are known, their hard decisions are checked
        # but a weak one (e.g. the trailer at the source's lower edge) does not veto the packet
        h = len(framing.header)
        self._payload = slice(h, h + framing.payload_bits)
        n = self.link.rows_per_chip
        f = self.config.sample_fraction
        self._offsets = np.linspace(0.5 - f / 2, 0.5 + f / 2, 5)  # sample points within a chip, in chips
        self._chip_grid = np.arange(framing.chips)[:, None] + self._offsets[None, :]  # (chips, 5), in chips
        self._chip_rows = self._chip_grid * n  # the same points in rows after the packet's start
        self._sample_weights = np.full(self._offsets.size, 1.0 / self._offsets.size)
        self._header_true = framing.header_bits.astype(bool)
        self._trailer_true = framing.trailer_bits.astype(bool)
        self._stuffed = framing.stuffed_positions
        # the known line bits' values (the payload's are not known: masked out) and the stuffed bits'
        # line positions with those of the bits before them, for the checks of :meth:`_decode_batch`
        self._expected = np.zeros(framing.line_bits, dtype=bool)
        self._expected[:h] = self._header_true
        self._expected[h + framing.payload_bits :] = self._trailer_true
        self._known = np.ones(framing.line_bits, dtype=bool)
        self._known[self._payload] = False
        self._stuffed_line = h + self._stuffed
        self._data_mask = np.ones(framing.payload_bits, dtype=bool)
        self._data_mask[self._stuffed] = False
        self._line_template = np.zeros((1, framing.line_bits), np.uint8)  # a packet's line bits, payload 0
        self._line_template[0, :h] = framing.header_bits
        self._line_template[0, h + framing.payload_bits :] = framing.trailer_bits
        self._data_line = h + np.flatnonzero(self._data_mask)  # the data bits' line positions
        self._bit_rows = 2 * n * np.arange(framing.line_bits)  # first row of each line bit, after the start
        # timing offsets tried when a candidate fails at its peak: 0.1 to 0.3 chip either way
        self._nudges = np.array([0.0] + [sgn * k * 0.1 * n for k in (1, 2, 3) for sgn in (1, -1)])
        cfg = self.config
        self._shifts = np.arange(-cfg.retime_span, cfg.retime_span + 1e-9, cfg.retime_step)  # re-timing's trials
        self._chip_edges = n * np.arange(framing.chips + 1)  # a packet's chip edges, in rows after its start

    # -- pieces ------------------------------------------------------------
    def _candidates(self, v: np.ndarray, lo: float = -np.inf, hi: float = np.inf,
                    top: float | None = None, sums: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Fractional rows in [lo, hi] where a header's first chip may begin.

        The header alone also serves where the trailer before it is out of view (dark
        rows at the source's edge); its extra chance peaks in data fail the header check,
        which is cheap (:meth:`_header_fails`).  Only the lags that can start a packet in
        [lo, hi] are correlated (with a local-maximum radius of margin either side), so a
        packet that could not lie wholly in the ROI costs nothing.
        """
        radius = max(1, int(self.link.rows_per_chip))
        cs, cs2 = _running_sums(v) if sums is None else sums
        # the header alone serves only where the trailer may be out of view: starts up to this row
        head_hi = np.inf if top is None else top + self._templates[0][1] + 2 * self.link.rows_per_chip
        peaks = []
        for j, (tpl, lead) in enumerate(self._templates):
            last = hi if j == 0 else min(hi, head_hi)
            a = int(max(0, np.floor(lo - lead) - radius))  # first lag correlated
            b = int(min(v.size - tpl.size, np.ceil(last - lead) + radius))  # last lag correlated
            if self.config.exhaustive:
                a, b = 0, v.size - tpl.size
            if b < a:
                continue
            seg = slice(a, b + tpl.size)
            r = _pearson_at_all_lags(v[seg], tpl, (cs[a : b + tpl.size + 1], cs2[a : b + tpl.size + 1]),
                                     self._centred[j])
            starts = _local_maxima(r, self.config.sync_threshold, radius) + (a + lead)
            if starts.size:
                peaks.append(starts[(starts >= lo) & (starts <= last)])
        if len(peaks) < 2:  # one template's peaks are already in order, each once
            return peaks[0] if peaks else np.zeros(0)
        c = np.sort(np.concatenate(peaks))
        return c[np.concatenate(([True], c[1:] != c[:-1]))] if c.size > 1 else c

    def _sample_rows_batch(self, starts: np.ndarray, n_rows: int) -> np.ndarray:
        """(K, chips * 5) rows read for packets starting at ``starts``."""
        pts = starts[:, None] + self._chip_grid.ravel()[None, :] * self.link.rows_per_chip
        return np.clip(np.round(pts).astype(int), 0, n_rows - 1)

    def _soft_bits(self, v: np.ndarray, starts: np.ndarray, rows: np.ndarray,
                   step: np.ndarray | None = None) -> np.ndarray:
        """(K, bits) second chip - first chip, each chip the mean of its sample points.

        ``rows``: the chips' sample points in rows after a packet's start (a slice of
        ``_chip_rows``); ``step``: :func:`_steps` of ``v`` when the caller has it.  The
        signal is read between rows by linear interpolation (``np.interp`` on the row grid,
        clamped at the ends), written out: the rows are a unit grid, so no search is
        needed, and ``np.interp`` costs about 20x more on these points.
        """
        pts = starts[:, None, None] + rows[None]
        np.maximum(pts, 0.0, out=pts)
        np.minimum(pts, v.size - 1, out=pts)
        i = pts.astype(np.intp)
        pts -= i  # the fraction of a row past row i
        pts *= (_steps(v) if step is None else step).take(i)
        pts += v.take(i)
        chips = pts @ self._sample_weights  # the mean of each chip's sample points (a reduction numpy does slowly)
        return chips[:, 1::2] - chips[:, 0::2]

    def _near_edge(self, starts: np.ndarray, n_bits: int, lit: tuple[float, float]) -> np.ndarray:
        """(K, n_bits): known (header, trailer) line bits read within ``edge_rows`` of the source's edge."""
        n = self.link.rows_per_chip
        e = self.config.edge_rows
        first = starts[:, None] + self._bit_rows[None, :n_bits]  # first row of each line bit
        near = (first < lit[0] + e) | (first > lit[1] - e - 2 * n)
        near[:, self._payload.start : self._payload.stop] = False
        return near

    def _may_be_near_edge(self, starts: np.ndarray, n_bits: int, lit: tuple[float, float]) -> bool:
        """Whether any of the first ``n_bits`` line bits of any packet at ``starts`` lies near the source's edge."""
        if starts.size == 0:
            return False
        n, e = self.link.rows_per_chip, self.config.edge_rows
        return bool(np.minimum.reduce(starts) < lit[0] + e
                    or np.maximum.reduce(starts) + self._bit_rows[n_bits - 1] > lit[1] - e - 2 * n)

    def _header_fails(self, v: np.ndarray, trial: np.ndarray, lit, step: np.ndarray | None = None) -> np.ndarray:
        """Failed header checks of packets starting at ``trial`` (any shape), from the header's chips only."""
        starts = trial.reshape(-1)
        h = len(self.framing.header)
        bad = (self._soft_bits(v, starts, self._chip_rows[: 2 * h], step) > 0) != self._header_true
        if lit is not None and self._may_be_near_edge(starts, h, lit):
            bad &= ~self._near_edge(starts, h, lit)
        return np.add.reduce(bad, axis=1).reshape(trial.shape)

    def _decode_batch(
        self, v: np.ndarray, starts: np.ndarray, lit: tuple[float, float] | None = None,
        step: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Failed checks (K,) and soft line bits (K, line_bits) of packets starting at each of ``starts``.

        Each chip is the mean of its sample points; soft bit = second chip - first.
        Checks: the header and trailer bits against their known values, and every
        stuffed bit against the bit before it.  Header or trailer bits read within
        ``edge_rows`` of the source's edge (``lit``) are forgiven: equalizers see only
        half the rows they need there.  Stuffed bits are always checked.
        """
        fr = self.framing
        starts = np.asarray(starts, dtype=np.float64).reshape(-1)
        soft = self._soft_bits(v, starts, self._chip_rows, step)
        bits = soft > 0
        known = bits != self._expected
        known &= self._known
        if lit is not None and self._may_be_near_edge(starts, fr.line_bits, lit):
            known &= ~self._near_edge(starts, fr.line_bits, lit)
        pos = self._stuffed_line
        stuffed_bad = bits.take(pos, axis=1) == bits.take(pos - 1, axis=1)
        return np.add.reduce(known, axis=1) + np.add.reduce(stuffed_bad, axis=1), soft

    def _doubts(self, v: np.ndarray, starts: np.ndarray, soft: np.ndarray, lit,
                step: np.ndarray | None = None) -> np.ndarray:
        """(K,) known bits of passing packets that only passed by doubt: header/trailer bits forgiven
        near the source's edge, and the previous packet's trailer (packets follow back to back) read
        wrong where it lies wholly in view."""
        fr = self.framing
        bits = soft > 0
        h, p = len(fr.header), fr.payload_bits
        wrong = np.zeros(bits.shape, dtype=bool)
        wrong[:, :h] = bits[:, :h] != self._header_true
        wrong[:, h + p :] = bits[:, h + p :] != self._trailer_true
        doubts = wrong.sum(axis=1).astype(np.float64)  # forgiven ones: passing packets failed none other
        t = len(fr.trailer)
        if t:
            n = self.link.rows_per_chip
            prev = starts - 2 * t * n  # where the previous packet's trailer began
            lo = 0.0 if lit is None else float(lit[0]) + self.config.edge_rows
            seen = (prev + self._offsets[0] * n >= max(lo, 0.0)) & (starts + self._offsets[-1] * n <= v.size - 1)
            if seen.any():
                before = self._soft_bits(v, prev[seen], self._chip_rows[: 2 * t], step) > 0
                doubts[seen] += (before != self._trailer_true).sum(axis=1)
        return doubts

    def _passing(self, fails: np.ndarray, soft: np.ndarray) -> np.ndarray:
        margin = np.minimum.reduce(np.abs(soft[..., self._payload]), axis=-1)
        return (fails <= self.config.max_violations) & (margin >= self.config.min_bit_margin)

    def _data(self, soft: np.ndarray) -> np.ndarray:
        """The data bits of a packet's soft line bits (the stuffed bits dropped)."""
        return (soft[self._payload][self._data_mask] > 0).astype(np.uint8)

    def _line_chips(self, line: np.ndarray) -> np.ndarray:
        """(P, chips) of packets whose line bits ``line`` (P, line_bits, uint8; from :attr:`_line_template`) hold
        their data bits: the stuffed bits set from the bits before them, then Manchester-coded."""
        line[:, self._stuffed_line] = 1 - line[:, self._stuffed_line - 1]
        return manchester.encode(line).reshape(len(line), -1)

    def _packet_chips(self, soft: np.ndarray) -> np.ndarray:
        """Chips of the packet whose data ``soft`` holds: known header and trailer, payload re-stuffed
        (``framing.packet_chips(self._data(soft))``, without the round trip through the data bits).
        ``soft``: one packet's soft line bits (bits,) or several (P, bits); chips (chips,) or (P, chips)."""
        soft2 = soft.reshape(-1, soft.shape[-1])
        line = np.repeat(self._line_template, len(soft2), axis=0)  # header and trailer known
        line[:, self._data_line] = soft2[:, self._data_line] > 0
        chips = self._line_chips(line).astype(np.float64)
        return chips.reshape(soft.shape[:-1] + (chips.shape[-1],))

    def chips_of(self, data_bits: list[str]) -> np.ndarray:
        """(P, chips) of packets with these data bits (``Packet.data_bits``, '0'/'1' strings of
        ``framing.data_bits``): header, stuffed payload and trailer, as :meth:`_packet_chips` makes them."""
        line = np.repeat(self._line_template, len(data_bits), axis=0)  # header and trailer known
        data = np.frombuffer("".join(data_bits).encode(), np.uint8).reshape(len(data_bits), -1)
        line[:, self._data_line] = data - 48  # '0'/'1' to 0/1
        return self._line_chips(line)

    def _retime(self, v: np.ndarray, start: float, soft: np.ndarray) -> float:
        """Sub-row start of one decoded packet (:meth:`_retime_batch` of one)."""
        return float(self._retime_batch(v, np.array([float(start)]), soft[None])[0])

    def _retime_batch(self, v: np.ndarray, starts: np.ndarray, soft: np.ndarray,
                      sums: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """Sub-row starts of decoded packets (P,): each the best correlation of its whole waveform with the signal.

        Each packet is correlated over its own segment of the signal (its span and ``retime_span`` rows
        either side), less the segment's mean, at every trial shift.  The waveform is piecewise
        constant (one level per chip, 0 outside the packet), so its inner product with the segment
        is a sum, over chips, of the signal's running sum (``sums``: :func:`_running_sums` of ``v``)
        at the chips' first rows, less the segment's mean times the rows the chips cover; the
        segment's energy comes from the running sum of squares.  No (shifts x rows) template and no
        segment is ever built, and all packets go in one batch.
        """
        cfg = self.config
        n = self.link.rows_per_chip
        cs, cs2 = _running_sums(v) if sums is None else sums
        chips = self._packet_chips(soft)[:, :, None]  # (P, C, 1)
        lo = np.maximum(0, np.floor(starts - cfg.retime_span - 1)).astype(np.int64)
        hi = np.minimum(v.size, np.ceil(starts + chips.shape[1] * n + cfg.retime_span + 1)).astype(np.int64)
        size = (hi - lo).astype(np.float64)[:, None]
        mean = (cs.take(hi) - cs.take(lo))[:, None] / size
        power = (cs2.take(hi) - cs2.take(lo))[:, None] - size * mean * mean  # |segment - its mean|^2
        # the first row of each chip (and the row after the last) at every shift, within each segment
        edges = ((starts[:, None] + self._shifts[None, :]) - lo[:, None])[:, :, None] + self._chip_edges[None, None, :]
        np.ceil(edges, out=edges)
        np.maximum(edges, 0, out=edges)
        np.minimum(edges, size[:, :, None], out=edges)
        first = edges.astype(np.int64)  # (P, shifts, chips + 1), in rows after the segment's start
        rows = (first[:, :, 1:] - first[:, :, :-1]).astype(np.float64)  # rows of each chip inside the segment
        total = (rows @ chips)[:, :, 0]  # chips are 0 or 1: the template's sum and its sum of squares
        first += lo[:, None, None]
        ends = cs.take(first)
        dot = ((ends[:, :, 1:] - ends[:, :, :-1]) @ chips)[:, :, 0] - mean * total
        energy = total - total * total / size  # |template - its mean|^2
        den = np.sqrt(np.maximum(energy, 0.0) * np.maximum(power, 0.0))
        r = np.where(den > 0, dot / np.maximum(den, 1e-300), -1.0)
        # shifts that move no chip edge across a row give the same correlation: the first of them wins
        best = np.argmax(r >= np.maximum.reduce(r, axis=1)[:, None] - 1e-12, axis=1)
        return starts + self._shifts[best]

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
        valid = np.asarray(eq.valid, dtype=bool)
        every_row = bool(valid.all()) and proven_finite(v)
        if not every_row:
            valid = valid & np.isfinite(v)
            if not valid.any():
                return DecodeResult()
            v = np.where(valid, v, 0.5)
        n = self.link.rows_per_chip
        span = self.framing.chips * n
        res = DecodeResult()
        first_pt = self._offsets[0] * n  # where, after a packet's start, its first sample lies
        last_pt = (self.framing.chips - 1 + self._offsets[-1]) * n

        def inside(start):  # every chip is read from rows of the ROI
            return (start + first_pt >= 0) & (start + last_pt <= v.size - 1)

        top = None
        everywhere = self.config.header_only_everywhere
        if everywhere is None:
            everywhere = eq.sync_on_header_alone
        if not everywhere:
            top = float(lit[0]) if lit is not None else 0.0
        sums = _running_sums(v)
        cands = self._candidates(v, -first_pt, v.size - 1 - last_pt, top, sums)  # straddling the ROI's edge: not guessed
        if not every_row and cands.size:
            # a chip would be read from rows the equalizer marked unusable
            rows = self._sample_rows_batch(cands, v.size)
            cands = cands[valid[rows].all(axis=1)]
        res.candidates = int(cands.size)
        if not cands.size:
            return res
        # every candidate at its sync peak and at small timing offsets (a noisy peak can sit a row
        # or two off); the sync peak wins if it passes, else the first offset that does.  The header
        # alone is checked first: a trial whose header fails cannot pass, and most chance sync peaks
        # fail there.  The rest is decoded in full.
        step = _steps(v)
        trial = cands[:, None] + self._nudges[None, :]
        ok = inside(trial)
        if not self.config.exhaustive:
            ok &= self._header_fails(v, trial, lit, step) <= self.config.max_violations
        soft = np.zeros(trial.shape + (self.framing.line_bits,))
        passed = np.zeros(trial.shape, dtype=bool)
        if ok.any():  # the trials whose header passed, in one batch (few: most chance peaks fail there)
            fails, sub = self._decode_batch(v, trial[ok], lit, step)
            soft[ok] = sub
            passed[ok] = self._passing(fails, sub)
        found = passed.any(axis=1)
        res.rejected = int((~found).sum())
        first = passed.argmax(axis=1)
        # overlapping passing candidates (both sync templates see most packets): the best one only.
        # Best = fewest doubts (known bits forgiven at the source's edge, a previous packet's trailer
        # in view that does not read as one), then the strongest.  Strength alone cannot tell a packet
        # from itself shifted by a bit where the header is followed by ones and the shifted trailer
        # falls near the edge: a sharp equalizer (mlse) gives both |soft| = 1 (issue 12).
        idx = np.flatnonzero(found)
        strength = np.add.reduce(np.abs(soft[idx, first[idx]]), axis=1) / soft.shape[-1]  # the mean |soft bit|
        doubts = self._doubts(v, trial[idx, first[idx]], soft[idx, first[idx]], lit, step) if idx.size > 1 else np.zeros(idx.size)
        picks = sorted(zip((-doubts).tolist(), strength.tolist(), idx.tolist()), reverse=True)
        chosen: list[int] = []
        for _, _, k in picks:
            if all(abs(trial[k, first[k]] - trial[c, first[c]]) >= span / 2 for c in chosen):
                chosen.append(k)
            else:
                res.rejected += 1
        # re-time each on its whole decoded packet; keep the new start only if it still passes, no worse
        # (the packets that moved are decoded again in one batch)
        starts = [float(trial[k, first[k]]) for k in chosen]
        softs = [soft[k, first[k]] for k in chosen]
        retimed = self._retime_batch(v, np.array(starts), np.array(softs), sums).tolist() if chosen else []
        moved = [(j, s1) for j, s1 in enumerate(retimed) if s1 != starts[j] and inside(s1)]
        if moved:
            f1, sf1 = self._decode_batch(v, np.array([s1 for _, s1 in moved]), lit, step)
            for (j, s1), ok1, sf in zip(moved, self._passing(f1, sf1), sf1):
                if ok1 and _mean_abs(sf) >= _mean_abs(softs[j]) - 1e-9:
                    starts[j], softs[j] = s1, sf
        accepted: list[tuple[float, Packet]] = []
        for start, sf in zip(starts, softs):
            data = self._data(sf)
            row = row0 + start
            accepted.append((start, Packet(
                frame=frame_index,
                row=int(round(row)),
                data_bits=bits_to_str(data),
                data_hex=bits_to_hex(data),
                timestamp_ns=timestamp_ns,
                score=min(max(_mean_abs(sf), 0.0), 1.0),
                row_exact=float(row),
            )))
        accepted.sort(key=lambda t: t[0])
        kept = self._on_one_train(accepted, eq.train_tolerance_bits)
        res.rejected += len(accepted) - len(kept)
        res.packets = [p for _, p in kept]
        return res

    def _on_one_train(self, accepted: list[tuple[float, Packet]],
                      tolerance_bits: float = 0.5) -> list[tuple[float, Packet]]:
        """The packets of one ROI that lie on one train: packets follow each other back to back
        (docs/spec.md, section 1), so every two starts differ by a whole number of packet lengths.

        A packet more than half a bit off the train the most packets agree on is a decode shifted by
        some bits, or a chance pass, and is dropped (benchmarks/other_camera.py, OV5647 562 µs: a
        packet two bits late with wrong data, its trailer forgiven at the source's edge, beside four
        on the train; correct packets lay within 0.24 bit of it in 29,132).  The tolerance grows by
        0.2 % of the distance between two packets, for a chip time that is slightly off.  Of two
        packets off each other's train, the surer one stays.  ``tolerance_bits``: the equalizer's
        (:attr:`Equalized.train_tolerance_bits`; the plain threshold places starts less sharply)."""
        if len(accepted) < 2:
            return accepted
        length = self.framing.chips * self.link.rows_per_chip
        bit = 2 * self.link.rows_per_chip
        starts = np.array([s for s, _ in accepted])
        gap = starts[:, None] - starts[None, :]
        off = np.abs((gap + length / 2) % length - length / 2)
        together = off <= tolerance_bits * bit + 2e-3 * np.abs(gap)
        scores = np.array([p.score for _, p in accepted])
        support = together.sum(axis=1) + (together @ scores) / (len(accepted) + 1.0)  # count, then score
        best = int(np.argmax(support))
        return [a for a, on in zip(accepted, together[best]) if on]
