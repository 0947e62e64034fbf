"""More of the source's columns in each of the ROI's 16, where the noise costs (column binning).

The ROI is 16 columns wide: the CAE's windows are 256 x 16 (docs/spec.md), and every equalizer
combines those columns into one row signal.  A source is usually much wider (occ-sim's 160 columns,
the other camera model's 180, a diffuser filling a good part of the frame), and every one of its
columns sees the same chips.  Averaging ``k`` adjacent columns into each ROI column leaves the data
as it is and divides the noise's power by up to ``k``: at 8 dB on the other camera model it took the
captures at BER <= 1e-3 from 16 to 39 of 39, and at 12 dB from 26 (docs/other_camera.md, finding 13).

Only where it pays: linearising 8 x 16 columns and averaging them costs about 0.19 ms a frame on the
x86-64 VM of docs/speed.md (0.11 ms the lookup table, 0.1 ms the mean), a fifth of a frame where a
CAE runs and a few per cent of one where ``mlse`` does.  So the preprocessor reads the ROI's SNR every
``every`` frames and bins

- while the SNR on the source's own 16 columns is under ``below_db`` (16 dB): then ``auto`` reads the
  binned ROI's SNR and chooses for it;
- or where, on the source's own columns, only ``mlse`` would hold (the pipeline's ``costly``: ``auto``'s
  table at the links the frames are decoded with, the self-calibration's among them, or ``--equalizer
  mlse``), whatever the SNR.  Then ``auto`` goes on choosing by the own
  columns' SNR, so ``mlse`` stays: on the other camera model a cheaper path that a binned ROI's SNR let
  through lost packets (the table was measured on occ-sim).  The other camera's hardest 20 dB scene,
  a texture under full flicker, went from 22 to 38 of 39 captures (finding 13).

It stops once the own columns' SNR (the binned reading less the gain the binning brought: the binned ROI's
first frame-to-frame reading against the own columns' where the band started, ``settle_gain``) is 3 dB over
``below_db`` and ``mlse`` is no longer the only path.  The noise
is read from frame to frame (receiver/frontend/activity.py: a static texture over the source, which
differs between columns, does not count; on clean scenes it agrees with ``auto``'s reading within
0.3 dB).  At 20 dB, where a CAE or the threshold holds, nothing changes: the bench's scenes, the fast
path's cost.

Which columns: those next to the ROI that are as bright as its own, over the lit rows (at least
``share`` of its light above the background), as far as they reach on both sides; ``k`` is how many
whole ROIs fit in them, up to ``max_factor``.  Their light is the same LED's, so they carry its data
in proportion.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class BinningConfig:
    enabled: bool = True
    max_factor: int = 8  # source columns averaged into each ROI column, at most
    below_db: float = 16.0  # bin while the ROI's SNR (per ROI column, its noise read frame to frame) is under this
    every: int = 30  # frames between two readings of the SNR (and of the source's extent)
    share: float = 0.7  # a column belongs to the source where it holds this share of the ROI's light


def source_extent(levels: np.ndarray, centre: int, bg: float, share: float) -> tuple[int, int]:
    """The run of columns around ``centre`` whose level above ``bg`` is at least ``share`` of the centre's:
    [first, last + 1) in the indices of ``levels``."""
    ref = float(levels[centre]) - bg
    if not ref > 0:
        return centre, centre + 1
    ok = (levels - bg) >= share * ref
    lo = centre
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    hi = centre + 1
    while hi < levels.size and ok[hi]:
        hi += 1
    return lo, hi


class ColumnBinning:
    """The binning in use: ``factor`` source columns into each of ``m`` ROI columns, from column ``first``."""

    def __init__(self, config: BinningConfig | None = None):
        self.config = config or BinningConfig()
        self.factor = 1
        self.first = 0  # the band's first frame column (when factor > 1)
        self._age: int | None = None  # frames since the last decision; None: none made yet
        # the ROI's SNR on the source's own 16 columns: read before binning, and while binning the binned
        # reading less the gain the binning brought (``gain_db``: first the preprocessor's one-frame readings of
        # both ROIs on the frame where it started, 10 log10(factor) until then; then :meth:`settle_gain`'s)
        self.own_snr_db: float | None = None
        self.gain_db: float | None = None
        # the own columns' reading when the band in use started, until the binned ROI's own frame-to-frame
        # reading settles ``gain_db`` against it (:meth:`settle_gain`)
        self.start_own_db: float | None = None
        # where binning also pays whatever the SNR (set by the pipeline): ``costly(link, own_snr_db)`` is True
        # where, on the source's own columns, only the costliest equalizer (mlse) would hold there
        self.costly: Callable[[object, float], bool] | None = None
        self.for_cost = False
        self.gains = np.ones(16, np.float32)  # each binned column's scale to one share of the source's light

    def key(self, col0: int) -> int:
        """What the averages over frames are kept for: ``col0`` unbinned, another number for each band."""
        return col0 if self.factor == 1 else -(self.first * 16 + self.factor)

    def pixels(self, plane: np.ndarray, col0: int, m: int, linearize) -> np.ndarray:
        """The ROI's linear pixels (rows, m): its own columns, or each the mean of ``factor`` of the band's."""
        k = self.factor
        w = plane.shape[1]
        if k > 1 and not (0 <= self.first <= col0 + m // 2 < self.first + m * k <= w):
            # the ROI moved out of the band (another source, a narrower frame): unbinned, decided again now
            self.factor, self._age, k = 1, None, 1
        if k == 1:
            return linearize(plane[:, col0 : col0 + m])
        wide = linearize(plane[:, self.first : self.first + m * k])
        # OpenCV's area resize of a whole factor is the plain mean of each k columns (a tenth of numpy's
        # reshape and mean on this VM)
        binned = cv2.resize(np.ascontiguousarray(wide), (m, wide.shape[0]), interpolation=cv2.INTER_AREA)
        return np.multiply(binned, self.gains, out=binned)

    def due(self) -> bool:
        if not self.config.enabled:
            return False
        self._age = 0 if self._age is None else self._age + 1
        return self._age == 0 or self._age >= self.config.every

    def decide_next(self) -> None:
        """Decide again on the next frame (the preprocessor moved to another colour plane: another SNR)."""
        self._age = None

    def settle_gain(self, binned_snr_db: float | None) -> None:
        """The binning's gain, from the binned ROI's first frame-to-frame SNR reading against the own columns'
        reading where the band started: the same reader on both sides.  The gain read on the start frame itself
        compares two one-frame readings (receiver/frontend/snr.py), which count a static texture over the source
        as noise; the binned mean of 8 columns keeps most of a texture's rows, so that gain came out at 2 dB where
        the frame-to-frame noise fell by 8 (the other camera model, a 20 % texture through MJPG at 15 dB:
        docs/other_camera.md, finding 21).  The own columns' SNR then read 6 dB high, the binning stopped at its next
        decision, started again one later, and each change restarted the static pattern's average.

        At most ``10 log10(factor)``: the mean of ``factor`` columns divides noise that is independent between them
        by ``factor`` and correlated noise by less.  The first binned reading may come after the scene changed (the
        activity check reads every 8th frame); a source that went from 6 to 35 dB there would read as a gain of
        37 dB, and the binning would never stop."""
        if self.factor > 1 and self.start_own_db is not None and binned_snr_db is not None:
            self.gain_db = min(max(0.0, binned_snr_db - self.start_own_db), 10 * math.log10(self.factor))
            self.start_own_db = None

    def own_snr(self, snr_db: float) -> float:
        """The SNR the ROI would have on the source's own columns, from this reading of the ROI as it is."""
        if self.factor == 1:
            return snr_db
        return snr_db - (self.gain_db if self.gain_db is not None else 10 * math.log10(self.factor))

    def decide(self, snr_db: float | None, plane: np.ndarray, col0: int, m: int, lit: tuple[int, int],
               linearize, bg: float, link: object = None) -> bool:
        """Bin or not, from the ROI's SNR (``snr_db``, of this frame's ROI as it was made), the decoding cost
        of the scene (``costly``, for ``link``) and the source's extent in this frame's lit rows (``lit``:
        frame rows).  Returns whether the binning changed."""
        cfg = self.config
        self._age = 0
        before = (self.factor, self.first)
        if snr_db is None:
            return False
        own = self.own_snr_db = self.own_snr(snr_db)
        costly = self.costly is not None and self.costly(link, own)
        self.for_cost = costly and own >= cfg.below_db  # binning for mlse's sake, not for the noise
        if self.factor > 1 and own > cfg.below_db + 3.0 and not costly:
            self.factor, self.gain_db, self.start_own_db = 1, None, None
        elif self.factor > 1 or own < cfg.below_db or costly:
            h, w = plane.shape
            a, b = max(0, lit[0]), min(h, lit[1])
            if b - a < 8:
                return False
            reach = m * cfg.max_factor
            x0, x1 = max(0, col0 - reach), min(w, col0 + m + reach)  # as far as the widest band could go
            levels = linearize(plane[a:b, x0:x1]).mean(axis=0, dtype=np.float64)  # each column's light, lit rows
            centre = min(w - 1, col0 + m // 2)
            lo, hi = source_extent(levels, centre - x0, bg, cfg.share)
            lo, hi = lo + x0, hi + x0
            k = max(1, min(cfg.max_factor, (hi - lo) // m))
            if self.factor > 1 and lo <= self.first and self.first + m * self.factor <= hi and self.factor >= k - 1:
                return False  # the band in use still lies on the source: kept (a move restarts the averages)
            if k == 1:
                self.factor, self.gain_db, self.start_own_db = 1, None, None
            else:
                if k != self.factor:
                    self.gain_db = None  # measured again at the next reading
                self.factor = k
                self.start_own_db = own  # (a band that starts or moves: its gain is read again)
                self.first = int(min(max(lo, centre - m * k // 2), hi - m * k))
                # the binned columns' share of the source's light differs more than 16 adjacent columns' (a
                # fall-off across the source): scaled to one gain, so that the difference of two columns is
                # noise alone (the SNR reading, receiver/frontend/snr.py, counts the rest as noise)
                light = levels[self.first - x0 : self.first - x0 + m * k].reshape(m, k).mean(axis=1) - bg
                self.gains = (float(np.mean(light)) / np.maximum(light, 1e-6 * float(np.max(light)))).astype(np.float32)
        return (self.factor, self.first) != before
