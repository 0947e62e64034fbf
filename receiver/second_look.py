"""A second look, with a stronger equalizer, at the rows where a packet is missing from the train.

Packets follow each other back to back (docs/spec.md, section 1), so the packets one equalizer decoded
in an ROI say where every other packet of that ROI starts: at whole packet lengths from them.  A slot
of that train that lies wholly within the source's lit rows and holds no decoded packet is a packet
the first equalizer lost.  :class:`SecondLook` runs a second equalizer (``mlse``, the reference) over
those rows only, with enough rows either side for its exposure filter and timing fit, and keeps what
it decodes on the train.

A packet the first equalizer decoded with a low score (its mean |soft bit| below ``DOUBT_SCORE``) is read
again the same way, and the second equalizer's reading, where it finds one on that slot, replaces it.

So the cheap equalizer runs on every frame and the expensive one only where the cheap one was seen to
fail or to doubt: a CAE that loses one packet in a few hundred costs a few per cent more on average, not the
reference's price on every frame (``--equalizer cae+mlse``; docs/decoding.md, "A second look").
A frame in which the first equalizer decoded nothing has no train of its own.  If one of the few frames
before it had packets (a transmitting scene that lost one frame's packets; a lit source that sends
nothing is not looked at again and again), that frame's train is carried over by the time between the
two frames' timestamps, and the slots it puts wholly within the lit rows are looked at; without
timestamps, the whole lit rows are, where they are long enough to hold a whole packet at any phase.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from receiver.decoder import DecodeResult, PacketDecoder
from receiver.equalizers.base import Equalizer
from receiver.frontend.preprocess import row_means
from receiver.phy import exposure as expo
from receiver.types import RoiSignal


@dataclass
class Slots:
    """The train's slots of one ROI that should hold a packet and do not (ROI rows of their starts)."""

    missing: list[float]
    expected: int  # slots wholly within the lit rows


def missing_slots(starts: list[float], length: float, bit: float, lit: tuple[float, float]) -> Slots:
    """Train slots (ROI rows) wholly inside ``lit`` with no packet start within half a bit of them.

    ``starts``: the decoded packets' starts (ROI rows, one train); ``length``: a packet's length in rows;
    each slot is predicted from its nearest decoded packet, so a chip time slightly off drifts no more
    than it does between two neighbouring packets."""
    if not starts or length <= 0:
        return Slots([], 0)
    s = sorted(float(x) for x in starts)  # a few packets an ROI: plain floats, not numpy calls
    lo, hi = float(lit[0]), float(lit[1]) - length
    if hi < lo:
        return Slots([], 0)
    k_lo = math.ceil((lo - s[0]) / length - 1e-9)
    k_hi = math.floor((hi - s[0]) / length + 1e-9)
    missing, expected = [], 0
    for k in range(k_lo, k_hi + 1):
        guess = s[0] + k * length
        near = min(s, key=lambda x: abs(x - guess))
        slot = near + round((guess - near) / length) * length
        if not lo - 1e-6 <= slot <= hi + 1e-6:
            continue
        expected += 1
        if min(abs(x - slot) for x in s) > bit / 2 + 2e-3 * abs(slot - near):
            missing.append(slot)
    return Slots(missing, expected)


class FlipCheck:
    """How much better a packet's own rows are explained with one of its payload bits flipped.

    The rows are the packet's chips through the exposure model (``receiver.phy.exposure``: row ``r``
    averages the waveform over ``[r, r + E)``), with a gain and an offset fitted to the packet's rows (those
    whose window lies wholly inside the packet, usable, lit and not clipped).  For the residual ``res`` of
    that fit and the change ``d`` a flip of bit ``j`` makes to the model, the flip lowers the squared error
    by ``2 res.d - |d|^2``; the evidence is that over ``|d|^2``, ``2 res.d / |d|^2 - 1``: about -1 where the
    decided bit is what the rows show, about +1 where its flip is, positive where the flip fits them better.
    So an equalizer's decisions are checked against the rows it was given, by a model that shares none of
    its weights.

    The model's matrices depend only on the link, the framing and where the packet starts within a row: they
    are made once per link for starts rounded to ``STEP`` rows (the decoder re-times packets in steps of 0.1
    row), and a packet costs a few products with them.
    """

    STEP = 0.1  # rows
    FOLLOW = 0.05  # the least correlation of a packet's rows with its model for them to count as showing it
    LINKS = 4  # the links whose matrices are kept (a calibration trial decodes each frame with two)

    def __init__(self) -> None:
        self._plans: dict[tuple, tuple[np.ndarray, ...]] = {}

    def _plan(self, key: tuple, p: float, e: float, n_chips: int, bits: slice, n: int) -> tuple[np.ndarray, ...]:
        """The model for each start ``q * STEP`` rows after a row (q = 0 .. 1 / STEP - 1), kept sparse, float32:
        (inner (Q, n), kk (Q, n, band), wb (Q, n, band), idx (Q, B, width), dl (Q, B, width), dl**2).  Row
        ``i`` of a packet is ``wb[q, i] @ chips[kk[q, i]]``: the non-zero part of its row of
        ``receiver.phy.exposure.overlap_matrix`` (0 outside the rows wholly inside the packet); a flip of bit
        ``j`` changes rows ``idx[q, j]`` by ``dl[q, j]`` times the gain."""
        plan = self._plans.pop(key, None)
        if plan is None:
            band = int(np.ceil(e / p)) + 2  # chips a row's window can cover
            width = int(np.ceil(e + 2 * p)) + 3  # rows a flip can change
            j = np.arange(bits.start, bits.stop)
            parts: list[list[np.ndarray]] = [[], [], [], [], []]
            for q in range(round(1.0 / self.STEP)):
                rel = np.arange(n) - q * self.STEP  # the rows after the packet's start
                ok = (rel >= 0) & (rel <= n_chips * p - e + 1e-9)
                w = expo.overlap_matrix(rel, e, 0.0, p, n_chips) * ok[:, None]
                kk = np.clip(np.floor(rel / p).astype(np.int64), 0, n_chips - 1)[:, None] + np.arange(band)[None, :]
                kk_in = np.minimum(kk, n_chips - 1)
                wb = np.where(kk < n_chips, np.take_along_axis(w, kk_in, axis=1), 0.0)
                raw = np.floor(2 * j * p - e).astype(np.int64)[:, None] - 1 + np.arange(width)[None, :]
                idx = np.clip(raw, 0, n - 1)
                dl = np.where((raw >= 0) & (raw < n), w[idx, 2 * j[:, None]] - w[idx, 2 * j[:, None] + 1], 0.0)
                for part, x in zip(parts, (ok, kk_in, wb, idx, dl)):
                    part.append(x)
            dl = np.asarray(parts[4], dtype=np.float32)
            plan = (np.asarray(parts[0], dtype=np.float32), np.asarray(parts[1], dtype=np.intp),
                    np.asarray(parts[2], dtype=np.float32), np.asarray(parts[3], dtype=np.intp), dl, dl * dl)
        self._plans[key] = plan  # the most recently used last
        while len(self._plans) > self.LINKS:
            self._plans.pop(next(iter(self._plans)))
        return plan

    def evidence(self, roi: RoiSignal, starts: np.ndarray, chips: np.ndarray, bits: slice) -> np.ndarray:
        """(K,) the evidence of the packets starting at ROI rows ``starts`` with chips ``chips`` (K, C) for
        a flip of any one line bit in ``bits``, the most of them; -inf where a packet has too few rows to
        tell, +inf where its rows do not follow its chips at all (a correlation under ``FOLLOW``)."""
        k = len(starts)
        out = np.full(k, -np.inf)
        link = roi.link
        p, e = link.rows_per_chip, link.exposure_us / link.row_period_us
        n_chips = chips.shape[1] if k else 0
        span = n_chips * p - e  # the last start of a row wholly inside the packet, after the packet's start
        if k == 0 or span < 8 * p:
            return out
        n = int(span) + 2
        inner, kk, wb, idx, dl, dl2 = self._plan((p, e, n_chips, bits.start, bits.stop), p, e, n_chips, bits, n)
        starts = np.asarray(starts, dtype=np.float64)
        # the rows' means, over the rows the packets span only (a product: 5x np.mean's speed)
        r0 = max(0, int(np.floor(starts.min())))
        r1 = min(roi.rows, int(np.floor(starts.max())) + n + 1)
        y = np.zeros(roi.rows, np.float32)
        y[r0:r1] = row_means(roi.pixels[r0:r1])
        finite = np.isfinite(y)
        usable = np.zeros(roi.rows, np.float32)  # 1 where a row counts: usable, lit, not clipped, finite
        lo_lit, hi_lit = (r0, r1) if roi.lit is None else (max(r0, int(roi.lit[0])), min(r1, int(roi.lit[1])))
        if hi_lit > lo_lit:
            usable[lo_lit:hi_lit] = np.asarray(roi.valid[lo_lit:hi_lit], dtype=bool) & finite[lo_lit:hi_lit]
        if roi.clipped is not None:
            usable[roi.clipped] = 0.0
        if not finite.all():
            y[~finite] = 0.0
        steps = inner.shape[0]
        c32 = chips.astype(np.float32)
        for i, s in enumerate(starts.tolist()):
            first = math.floor(s)
            q = round((s - first) / self.STEP)
            if q == steps:  # rounded up to the next row
                first, q = first + 1, 0
            lo, hi = max(first, 0), min(first + n, y.size)
            if hi - lo < 8 * p:  # (also a packet wholly outside the ROI)
                continue
            mask = np.zeros(n, np.float32)
            mask[lo - first : hi - first] = usable[lo:hi]
            mask *= inner[q]
            cnt = float(mask.sum())
            if cnt < 8 * p:
                continue
            yy = np.zeros(n, np.float32)
            yy[lo - first : hi - first] = y[lo:hi]
            yy *= mask
            m = np.einsum("ib,ib->i", wb[q], c32[i][kk[q]])  # the model's rows, 0 outside the inner rows
            m *= mask
            sm, sy, smm, smy, syy = float(m.sum()), float(yy.sum()), float(m @ m), float(m @ yy), float(yy @ yy)
            var, vary, cov = cnt * smm - sm * sm, cnt * syy - sy * sy, cnt * smy - sm * sy
            if not var > 1e-12 * max(cnt * smm, 1e-300):
                continue
            if not (vary > 1e-9 * max(cnt * syy, 1e-300) and cov > self.FOLLOW * math.sqrt(var * vary)):
                out[i] = np.inf  # the rows do not follow the packet's chips (correlation under FOLLOW)
                continue
            gain = cov / var
            m *= np.float32(gain)
            yy -= m
            yy -= np.float32((sy - gain * sm) / cnt)
            yy *= mask  # the residual
            num = np.einsum("bw,bw->b", dl[q], yy[idx[q]])  # (B,)
            den = np.einsum("bw,bw->b", dl2[q], mask[idx[q]])
            den *= np.float32(gain)
            sign = 1.0 - 2.0 * c32[i, 2 * bits.start : 2 * bits.stop : 2]
            good = den > 0
            if good.any():
                out[i] = 2.0 * float(np.max(sign[good] * num[good] / den[good])) - 1.0
        return out


def segments(slots: list[float], length: float, pad: float, n_rows: int) -> list[tuple[int, int]]:
    """ROI row ranges [a, b) covering each slot and ``pad`` rows either side, overlapping ones merged."""
    out: list[tuple[int, int]] = []
    for s in sorted(slots):
        a, b = max(0, int(np.floor(s - pad))), min(n_rows, int(np.ceil(s + length + pad)))
        if out and a <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b))
        else:
            out.append((a, b))
    return out


class SecondLook:
    """Fills the missing slots of an ROI's packet train with a second equalizer's packets.

    ``pad_bits``: rows either side of a slot, in bits, on top of the exposure's own length (the rows
    whose windows reach into the slot): context for the second equalizer's gain, offset and timing fit.
    """

    #: a frame with no packet from the first equalizer gets a look over all its lit rows only if one of
    #: this many frames before it had packets
    RECENT_FRAMES = 4
    #: a first equalizer's packet scoring below this (its mean |soft bit|) is read again by the second: on
    #: the other camera model (docs/other_camera.md) the CAE's packets with wrong bits scored 0.39-0.99,
    #: most below 0.9, where 1.6 % of its right ones did
    DOUBT_SCORE = 0.9
    #: a first equalizer's packet whose rows one flipped payload bit explains better (:class:`FlipCheck`
    #: above this) is read again too: on the other camera model the two CAE packets with a wrong bit that
    #: scored over DOUBT_SCORE (0.94, 0.97) had evidence 0.38 and 0.51; 1,661 right ones, -0.11 and less
    FLIP_DOUBT = 0.0
    #: the flip check runs at this ESR and above: a CAE's sure packets with wrong bits came at ESR 5.0-7.5 on the
    #: other camera model, and of the validation table's 298 cae+mlse and cae-fast+mlse cells at 10 dB or more
    #: with wrong bits and no packet lost (session 19's), none lies below ESR 3.5; below, the check's 0.2 ms a
    #: frame would buy nothing measured
    FLIP_ESR = 3.0

    def __init__(self, pad_bits: float = 3.0):
        self.pad_bits = float(pad_bits)
        self.looks = 0  # segments looked at again
        self.rows = 0  # rows looked at again
        self.found = 0  # packets the second look added
        self.replaced = 0  # doubtful packets whose data the second look read otherwise
        self.flipped = 0  # packets doubted for their flip evidence alone
        self.flip_check = FlipCheck()
        self._since_packets = self.RECENT_FRAMES  # frames since the last one with packets
        self._train: tuple[int, float] | None = None  # (timestamp_ns, a packet's start in frame rows), last seen

    @staticmethod
    def _start(p) -> float:
        return float(p.row_exact if p.row_exact is not None else p.row)

    def _predicted(self, roi: RoiSignal, length: float, lit: tuple[float, float],
                   timestamp_ns: int | None) -> list[float] | None:
        """For a frame without packets: the train's slots wholly in the lit rows (ROI rows), carried over from
        the last frame with packets by the time between the two frames (the rows run on at one per row
        period, the packets at one per packet length); None where that cannot be told (no timestamps)."""
        if self._train is None or timestamp_ns is None:
            return None
        ts0, start0 = self._train
        rows_on = (timestamp_ns - ts0) * 1e-3 / roi.link.row_period_us
        phase = (start0 - rows_on - roi.row0) % length
        k0 = int(np.ceil((lit[0] - phase) / length))
        return [phase + k * length for k in range(k0, k0 + 64) if lit[0] <= phase + k * length <= lit[1] - length]

    def doubtful(self, roi: RoiSignal, packets: list, decoder: PacketDecoder) -> list:
        """The packets to read again: those scoring under ``DOUBT_SCORE``, and, at ``FLIP_ESR`` and above, those
        whose rows a flipped payload bit explains better (:class:`FlipCheck` over ``FLIP_DOUBT``)."""
        sure = [p for p in packets if p.score >= self.DOUBT_SCORE]
        flipped: set[int] = set()
        if sure and roi.link.esr >= self.FLIP_ESR:
            fr = decoder.framing
            h = len(fr.header)
            evidence = self.flip_check.evidence(roi, np.array([self._start(p) - roi.row0 for p in sure]),
                                                decoder.chips_of([p.data_bits for p in sure]),
                                                slice(h, h + fr.payload_bits))
            flipped = {id(p) for p, g in zip(sure, evidence) if g > self.FLIP_DOUBT}
            self.flipped += len(flipped)
        return [p for p in packets if p.score < self.DOUBT_SCORE or id(p) in flipped]

    def fill(self, roi: RoiSignal, first: DecodeResult, equalizer: Equalizer, decoder: PacketDecoder,
             frame_index: int, timestamp_ns: int | None = None) -> DecodeResult:
        link = roi.link
        n = link.rows_per_chip
        length, bit = decoder.framing.chips * n, 2 * n
        lit = roi.lit if roi.lit is not None else (0, roi.rows)
        # the slots looked at: packets the decoder would publish, whose rows may run up to its edge_rows past the
        # lit rows (it forgives the header and trailer there); a packet 2 rows past them had been left lost
        e = decoder.config.edge_rows
        seen = (max(0.0, lit[0] - e), min(float(roi.rows), lit[1] + e))
        pad = link.exposure_us / link.row_period_us + self.pad_bits * bit
        doubtful = self.doubtful(roi, first.packets, decoder)
        if not first.packets:
            recent = self._since_packets < self.RECENT_FRAMES
            self._since_packets += 1
            if not recent:
                return first
            slots = self._predicted(roi, length, seen, timestamp_ns)
            if slots is None:  # no train to carry over: the whole lit rows, if they must hold a whole packet
                if lit[1] - lit[0] < 2 * length:
                    return first
                slots = [float(s) for s in np.arange(lit[0], lit[1] - length + 1e-9, bit / 2)]
            if not slots:  # no whole packet in view in this frame: nothing was lost
                return first
            tolerance = pad  # a carried-over train is good to a few rows; the decoder's checks stand
        else:
            self._since_packets = 0
            best = max(first.packets, key=lambda p: p.score)
            if timestamp_ns is not None:
                self._train = (timestamp_ns, self._start(best))
            starts = [self._start(p) - roi.row0 for p in first.packets]
            slots = missing_slots(starts, length, bit, seen).missing
            slots += [self._start(p) - roi.row0 for p in doubtful]
            if not slots:
                return first
            tolerance = bit / 2
        packets = list(first.packets)
        doubts = {id(p) for p in doubtful}
        out = DecodeResult(packets, first.candidates, first.rejected)
        for a, b in segments(slots, length, pad, roi.rows):
            sub = RoiSignal(roi.pixels[a:b], row0=roi.row0 + a, link=link, valid=roi.valid[a:b],
                            lit=(max(0, int(lit[0]) - a), min(b - a, int(lit[1]) - a)))
            self.looks += 1
            self.rows += b - a
            eq = equalizer.equalize(sub)
            got = decoder.decode(eq, sub.row0, frame_index, timestamp_ns, lit=sub.lit)
            out.candidates += got.candidates
            out.rejected += got.rejected
            for p in got.packets:
                start = self._start(p) - roi.row0
                on_slot = any(abs(start - s) <= tolerance for s in slots if a <= s < b)
                dist = [(q, abs(self._start(q) - roi.row0 - start)) for q in packets]
                near = [q for q, d in dist if d < length / 2]
                doubted = [q for q, d in dist if d <= tolerance and id(q) in doubts]
                if on_slot and doubted:  # the reference's reading of a packet the first equalizer was unsure of
                    packets.remove(doubted[0])
                    packets.append(replace(p))
                    self.replaced += int(p.data_bits != doubted[0].data_bits)
                elif on_slot and not near:
                    packets.append(replace(p))
                    self.found += 1
                else:
                    out.rejected += 1
        packets.sort(key=self._start)
        if packets and not first.packets and timestamp_ns is not None:
            self._train = (timestamp_ns, self._start(max(packets, key=lambda p: p.score)))
        return out
