"""Preprocessing: from a camera frame to the linear-light ROI the equalizers need.

Steps, each a small function:

1. pick the colour plane that carries the signal;
2. subtract the black level and invert the camera's gamma (sRGB, power law,
   linear) through a lookup table, so values are linear light in 0..1;
3. find the source's columns: the ``M`` adjacent columns whose row-to-row
   changes agree best (the bands are common to every column of the source,
   noise is not), with the brightest band as the fallback when nothing is
   modulated; the search runs on every fourth column only and its result is
   kept for later frames;
4. find the lit rows in those columns (the source's image), to sub-chip
   precision at both edges;
5. compensate the vertical fall-off of the source's light by dividing by a
   smooth (polynomial) fit of the local mean level;
6. take out a static pattern over the source (ambient light on the diffuser),
   measured over the frames before this one, where it stands out of that
   average's noise (``receiver.frontend.ambient``);
7. take out the ambient light's mains flicker, fitted in this frame at 100 or
   120 Hz where it stands out of the data (``receiver.frontend.flicker``);
8. tell whether the source is sending: a modulation that stands out of the
   noise from frame to frame (``receiver.frontend.activity``); a steady or
   saturated source is not decoded.

Only the ROI columns of a frame are ever converted to float at full height.
"""

from __future__ import annotations

import copy
import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from receiver.frontend.activity import ActivityCheck, ActivityConfig
from receiver.frontend.ambient import AmbientConfig, AmbientCorrection, AmbientPattern
from receiver.frontend.binning import BinningConfig, ColumnBinning
from receiver.frontend.flicker import FlickerConfig, FlickerFit
from receiver.frontend.planes import PLANES, PlaneChoice, PlaneConfig, clipped_counts, clipped_share, clipping, plane_index
from receiver.frontend.snr import estimate_snr_db
from receiver.types import RoiSignal
from receiver.phy.gamma import check_gamma, decode_gamma
from receiver.phy.link import LinkParams
from receiver.types import Frame, SceneInfo, proven_finite

CHANNELS = {"red": 0, "green": 1, "blue": 2}


class PreprocessError(ValueError):
    """A frame that cannot be preprocessed at all (wrong shape or type)."""


@dataclass
class PreprocessConfig:
    columns: int = 16  # M, the CAE's input width
    column_stride: int = 4  # column subsampling of the ROI search
    redetect_every: int = 30  # frames between two column searches
    min_contrast: float = 0.01  # lit minus background, linear light, below which there is no source
    modulation_z: float = 6.0  # significance of common row changes that counts as a modulated source
    falloff_degree: int = 4
    level_memory: int = 16  # frames over which the source's light profile is averaged
    geometry_every: int = 8  # once the profile is averaged, lit rows and fall-off are re-fitted every N frames
    # (sooner when the source dims or goes dark in a frame); 8 frames = 0.27 s at 30 fps
    saturation_level: float = 0.995
    column_offset: int | None = None  # force the ROI's first column (skips the search)
    ambient: AmbientConfig = field(default_factory=AmbientConfig)  # a static pattern over the source
    flicker: FlickerConfig = field(default_factory=FlickerConfig)  # the ambient light's mains flicker
    activity: ActivityConfig = field(default_factory=ActivityConfig)  # is the source sending at all
    binning: BinningConfig = field(default_factory=BinningConfig)  # more source columns in each ROI column
    planes: PlaneConfig = field(default_factory=PlaneConfig)  # another colour plane where the configured one clips


@dataclass
class PreprocessResult:
    roi: RoiSignal | None
    col0: int | None = None
    lit: tuple[int, int] | None = None  # frame rows [start, stop)
    # what went wrong, without the frame's number (whoever logs it says which frame: the daemon
    # rolls warnings up by kind, so a text must not change from frame to frame for the same kind)
    warnings: list[str] = field(default_factory=list)
    modulated: bool = False
    ambient: AmbientCorrection | None = None  # the static pattern taken out of this frame's ROI, if any
    # the room light's flicker being taken out: (rate Hz, amplitude, chi-square) of its last fit; None: not
    flicker: tuple[float, float, float] | None = None
    # whether the source's rows carry a modulation that stands out of their noise (activity.py): False, the
    # frame is not to be decoded; ``activity``: that ratio pooled over recent frames (None: not measured yet)
    sending: bool = True
    activity: float | None = None
    binned: int = 1  # source columns averaged into each ROI column (binning.py)
    plane: str = ""  # the colour plane this frame's ROI was read from (planes.py): the configured channel, or
    # another where that one clips or another has far more light


# -- 1-2: plane and linearisation -----------------------------------------

def select_plane(image: np.ndarray, channel: str, colours: str = "RGB") -> np.ndarray:
    """The 2-D plane that carries the signal (a view when possible); ``colours``: the order of a colour
    image's planes (:attr:`receiver.types.Frame.colours`)."""
    if image.ndim == 2:
        return image
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise PreprocessError(f"frame must be H x W or H x W x 3, got shape {image.shape}")
    if channel == "gray":
        if colours.upper().startswith(("RGB", "BGR")):
            return image[..., :3].mean(axis=2, dtype=np.float32).astype(image.dtype, copy=False)
        order = [plane_index(colours, c) for c in PLANES]
        return image[..., order].mean(axis=2, dtype=np.float32).astype(image.dtype, copy=False)
    if channel not in CHANNELS:
        raise PreprocessError(f"unknown channel {channel!r} (red, green, blue or gray)")
    try:
        return image[..., plane_index(colours, channel)]
    except ValueError:
        raise PreprocessError(f"frame planes {colours!r} hold no {channel} plane") from None


class Linearizer:
    """Black level + inverse gamma, through a lookup table for integer frames."""

    def __init__(self, scene: SceneInfo):
        self.gamma = scene.gamma
        self.black = float(scene.black_level)
        self.bit_depth = int(scene.bit_depth)
        self._luts: dict[int, np.ndarray] = {}
        try:
            check_gamma(self.gamma)  # now, not at the first frame
        except ValueError as exc:
            raise PreprocessError(str(exc)) from None

    def _lut(self, full: int) -> np.ndarray:
        lut = self._luts.get(full)
        if lut is None:
            codes = np.arange(full + 1, dtype=np.float64)
            span = max(full - self.black, 1e-9)
            lut = decode_gamma((codes - self.black) / span, self.gamma).astype(np.float32)
            self._luts[full] = lut
        return lut

    @staticmethod
    def always_finite(dtype: np.dtype) -> bool:
        """Whether frames of ``dtype`` come out finite by construction (integers: a table of clipped values)."""
        return np.dtype(dtype).kind in "ui"

    def __call__(self, plane: np.ndarray) -> np.ndarray:
        if plane.dtype == np.uint8:
            if plane.ndim == 2:  # OpenCV's table lookup: about 3x numpy's gather on a small ROI
                return cv2.LUT(np.ascontiguousarray(plane), self._lut(255))
            return self._lut(255).take(plane)
        if plane.dtype == np.uint16:
            full = 65535 if self.bit_depth > 16 or self.bit_depth <= 8 else (1 << self.bit_depth) - 1
            return self._lut(full).take(np.minimum(plane, full))
        if plane.dtype.kind == "f":
            p = plane.astype(np.float32, copy=False)
            black = self.black if self.black < 1 else 0.0
            lin = decode_gamma((p - black) / (1 - black), self.gamma).astype(np.float32)
            return np.where(np.isfinite(p), lin, np.nan).astype(np.float32)
        raise PreprocessError(f"unsupported frame dtype {plane.dtype} (uint8, uint16 or float)")


# -- 3: columns ----------------------------------------------------------

def _box(x: np.ndarray, n: int, axis: int = 0) -> np.ndarray:
    """Centred moving average of odd-ish length ``n`` with edge-normalised ends."""
    n = max(1, int(n))
    if n == 1:
        return x.astype(np.float64)
    c = np.cumsum(np.insert(x.astype(np.float64), 0, 0.0, axis=axis), axis=axis)
    size = x.shape[axis]
    lo = np.clip(np.arange(size) - n // 2, 0, size)
    hi = np.clip(np.arange(size) + (n - n // 2), 0, size)
    take = lambda idx: np.take(c, idx, axis=axis)  # noqa: E731
    shape = [1] * x.ndim
    shape[axis] = size
    return (take(hi) - take(lo)) / (hi - lo).reshape(shape)


# A modulated ROI keeps its columns while their modulation is this share of the best band's: on a wide
# source the best band wanders with the noise (and an ambient pattern's own gradients), and a move restarts
# the averages over frames (the light profile's, so the lit rows and fall-off are fitted again on the next
# frames, and the ambient pattern's, so the frames after it would go uncorrected)
STAY_MODULATED = 0.8
EDGE_TRIM = 0.015  # the share of each band's rows whose common row changes are clipped in the column search: 16 rows of
# 1,080, an object's two soft edges (6 rows each) with room


def _band_significance(bandsum: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Of each band's common row changes (rows, bands): their mean, and its significance (the mean over its
    standard error)."""
    m = bandsum.mean(axis=0)
    return m, m / (bandsum.std(axis=0) + 1e-30) * np.sqrt(bandsum.shape[0])


def find_columns(lin: np.ndarray, width: int, stride: int, modulation_z: float,
                 prefer: int | None = None, stay: float | None = None) -> tuple[int, bool, float]:
    """First column of the best ``width``-column band in a column-subsampled linear plane.

    ``lin`` holds every ``stride``-th column of the frame.  Returns the band's first
    frame column, whether a modulated source was found, and its significance.
    ``prefer``: the first column in use.  ``stay``: a modulated band in use is kept while its modulation
    is this share of the best band's (None: the best band is taken).  When no band is significantly modulated
    (the brightness fallback), it is kept (returned as is) while its band is nearly
    as bright as the brightest (90 % above the median), so noise does not move the
    ROI around on a wide source (each move restarts the ROI's averaged light profile).
    """
    rows, cols = lin.shape
    band = max(1, width // stride)
    if cols < 2:
        return 0, False, 0.0
    d = np.diff(lin, axis=0)
    prod = d[:, :-1] * d[:, 1:]  # common row changes of neighbouring sampled columns
    k = min(band, prod.shape[1])
    bandsum = prod[:, : prod.shape[1] - k + 1].copy()  # (rows-1, n_bands): sums of k neighbouring products
    for j in range(1, k):
        bandsum += prod[:, j : prod.shape[1] - k + 1 + j]
    m, z = _band_significance(bandsum)
    best = int(np.argmax(m))  # the strongest common modulation; z says whether it is real
    p = None if prefer is None else prefer // stride
    if z[best] >= modulation_z:
        if stay is not None and p is not None and 0 <= p < m.size and z[p] >= modulation_z and m[p] >= stay * m[best]:
            assert prefer is not None
            return int(prefer), True, float(z[p])
        return best * stride, True, float(z[best])
    bright = _box(lin.mean(axis=0), band, axis=0)
    top = int(np.argmax(bright))
    if bandsum.shape[0] > 20:
        # nothing significant: the brightest band, but of those whose common changes are significant once each
        # band's largest EDGE_TRIM of them are clipped, where there are any.  A steady lamp's top and bottom
        # edges are a few rows of large common changes that no data makes; they outscored a source's weak bands
        # at a long exposure, and a lamp 1.5 times the LED's light beside it, the brightest band, took the ROI
        # at ESR 5-7 (docs/other_camera.md, finding 19).  Clipped, they are not significant; the source is.
        kth = int((1.0 - EDGE_TRIM) * (bandsum.shape[0] - 1))
        cap = np.partition(np.abs(bandsum), kth, axis=0)[kth]
        np.clip(bandsum, -cap, cap, out=bandsum)
        starts = (_band_significance(bandsum)[1] >= modulation_z).nonzero()[0]
        if starts.size:
            sig = np.zeros(bright.size, dtype=bool)
            sig[np.minimum(starts + band // 2, bright.size - 1)] = True  # each band's middle column
            top = int(np.argmax(np.where(sig, bright, -np.inf)))
    if p is not None:
        centre = p + band // 2
        floor = float(np.median(bright))
        if 0 <= centre < bright.size and bright[centre] - floor >= 0.9 * (bright[top] - floor):
            assert prefer is not None  # p is prefer // stride
            return int(prefer), False, float(z[best])
    return max(0, top - band // 2) * stride, False, float(z[best])


def refine_columns(lin_cols: np.ndarray, width: int) -> int:
    """Best ``width``-column band inside a full-resolution strip (offset within the strip)."""
    d = np.diff(lin_cols, axis=0)
    prod = (d[:, :-1] * d[:, 1:]).mean(axis=0)
    if prod.size < width - 1 or not np.any(prod > 0):
        bright = lin_cols.mean(axis=0)
        c = np.convolve(bright, np.ones(width), mode="valid")
        return int(np.argmax(c))
    c = np.convolve(prod, np.ones(width - 1), mode="valid")
    return int(np.argmax(c))


def percentiles(x: np.ndarray, qs) -> list[float]:
    """``np.percentile(x, q)`` (linear interpolation) for each ``q`` of ``qs``, by partial sorting."""
    x = np.asarray(x, dtype=np.float64).ravel()
    n = x.size
    pos = [(n - 1) * float(q) / 100.0 for q in qs]
    low = [math.floor(p) for p in pos]
    part = np.partition(x, sorted(set(low) | {min(n - 1, i + 1) for i in low}))
    out = []
    for p, i in zip(pos, low):
        a, b = float(part[i]), float(part[min(n - 1, i + 1)])
        out.append(a + (p - i) * (b - a))
    return out


def _opencv_median(x: np.ndarray, k: int) -> np.ndarray | None:
    """OpenCV's median filter along a finite float32 row (None for other input), the same values.

    ``cv2.medianBlur`` takes a 2-D image; on one row with its edges repeated (OpenCV's border
    for it), each k x k window holds its k values k times each, so their median is theirs.
    10x faster than the selection network below on a 1,036-row ROI.
    """
    if x.dtype != np.float32 or x.ndim != 1 or x.size < 2 or not proven_finite(x):
        return None
    return cv2.medianBlur(np.ascontiguousarray(x).reshape(1, -1), k).reshape(-1)


def running_median5(x: np.ndarray) -> np.ndarray:
    """Median of each 5-sample neighbourhood (the ends repeat the edge samples), exact.

    A selection network of minima and maxima over five shifted views: the same
    values as ``np.median`` over a sliding window, without sorting every window
    (OpenCV's median filter where it applies: :func:`_opencv_median`).
    """
    fast = _opencv_median(x, 5)
    if fast is not None:
        return fast
    p = np.pad(x, 2, mode="edge")
    a, b, c, d, e = (p[i : i + x.size] for i in range(5))
    lo_ab, hi_ab = np.minimum(a, b), np.maximum(a, b)
    lo_cd, hi_cd = np.minimum(c, d), np.maximum(c, d)
    f = np.maximum(lo_ab, lo_cd)  # the 2nd..4th smallest of a..d lie between f and g
    g = np.minimum(hi_ab, hi_cd)
    lo, hi = np.minimum(f, g), np.maximum(f, g)
    return np.maximum(lo, np.minimum(e, hi))  # median of (e, f, g)


def _mean(x: np.ndarray) -> float:
    """``float(np.mean(x))`` of a 1-D array, the same value, without numpy's Python-level wrapper."""
    return float(np.add.reduce(x) / x.size)


@functools.lru_cache(maxsize=8)
def _mean_weights(m: int, dtype: np.dtype) -> np.ndarray:
    w = np.full(m, 1.0 / m, dtype=dtype)
    w.flags.writeable = False
    return w


def row_means(pixels: np.ndarray) -> np.ndarray:
    """Mean of each row of a (rows, M) float plane (a matrix-vector product: one fast pass)."""
    return pixels @ _mean_weights(pixels.shape[1], pixels.dtype)


def running_median3(x: np.ndarray) -> np.ndarray:
    """Median of each 3-sample neighbourhood (the ends repeat the edge samples), exact."""
    fast = _opencv_median(x, 3)
    if fast is not None:
        return fast
    p = np.pad(x, 1, mode="edge")
    a, b, c = p[:-2], p[1:-1], p[2:]
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))


def repair_outlier_rows(pixels: np.ndarray, k: float = 8.0, level: np.ndarray | None = None,
                        rows_per_chip: float = 5.0) -> np.ndarray:
    """Indices of rows that jump far out of their neighbourhood (hot or dead rows); repaired in place.

    ``level``: the rows' means, if already known (their repaired rows are updated too).
    ``rows_per_chip``: the link's; the shortest run of rows that real signal can make is one chip.

    A running median keeps runs of rows at least half its length plus one and removes shorter
    spikes: 5 rows wide when a chip spans 3 rows or more, 3 rows wide for chips of 2 to 3 rows
    (a 2-row chip or gap survives it).  With chips shorter than 2 rows a single row can be real
    signal, so nothing is repaired.  A row whose mean departs from the median by more than ``k``
    robust standard deviations is replaced by its neighbours' mean.
    """
    if rows_per_chip < 2:
        return np.zeros(0, dtype=int)
    if level is None:
        level = row_means(pixels)
    n = level.size
    if n < 7:
        return np.zeros(0, dtype=int)
    med = running_median5(level) if rows_per_chip >= 3 else running_median3(level)
    dev = level - med
    size = np.abs(dev)
    big = np.abs(med)
    # the 90th percentile of |dev|: robust to a few spikes, and not zero where the
    # running median equals most rows (monotone stretches of a smooth signal)
    scale = percentiles(size, [90])[0] / 1.645 + 1e-6 * max(float(np.maximum.reduce(big)), 1e-12)
    big *= 0.05
    big += k * scale
    bad = (size > big).nonzero()[0]
    if bad.size > max(3, n // 50):  # many "outliers": that is the signal, not defects
        return np.zeros(0, dtype=int)
    if rows_per_chip < 3 and bad.size > 1:
        # a 3-row median beside a spike can flag the spike's real neighbour (at a chip edge): of
        # adjacent flagged rows keep the one that departs most
        mag = np.abs(dev[bad])
        keep = np.ones(bad.size, dtype=bool)
        for j in range(1, bad.size):
            if bad[j] == bad[j - 1] + 1:
                if mag[j] > mag[j - 1]:
                    keep[j - 1] = False
                else:
                    keep[j] = False
        bad = bad[keep]
    for r in bad:
        lo, hi = max(0, int(r) - 1), min(n - 1, int(r) + 1)
        neighbours = [i for i in (lo, hi) if i != r and i not in bad]
        if neighbours:
            pixels[r] = pixels[neighbours].mean(axis=0)
            level[r] = pixels[r].mean()
    return bad


# -- 4-5: lit rows and fall-off --------------------------------------------

SOFT_EDGE_KEEP = 0.8  # a lit row keeps at least this share of its fall-off profile's light (trim_soft_edges)


def find_lit_rows(
    level: np.ndarray, rows_per_chip: float, min_contrast: float, box_chips: float = 8.0
) -> tuple[int, int] | None:
    """Rows [start, stop) lit by the source, from the per-row mean of the ROI columns.

    The mean over 8 chips is nearly data-independent for Manchester chips (a
    shorter box will do on a level averaged over frames); an edge of the source
    shows up there as a ramp whose midpoint is the edge itself.
    """
    box = max(3, int(round(box_chips * rows_per_chip)))
    sm = _box(np.nan_to_num(level), box)
    bg, pk = percentiles(sm, [1, 99])
    if not pk - bg >= min_contrast:
        return None
    lit = sm > bg + 0.25 * (pk - bg)
    if not lit.any():
        return None
    # longest run
    edges = np.flatnonzero(np.diff(np.concatenate([[0], lit.astype(np.int8), [0]])))
    starts, stops = edges[0::2], edges[1::2]
    i = int(np.argmax(stops - starts))
    a, b = int(starts[i]), int(stops[i])
    n = len(level)
    # refine each edge on the unsmoothed level: the first and last rows clearly above the background
    raw = np.nan_to_num(level, nan=bg)
    inner = percentiles(raw[a:b], [50])[0]
    thr = bg + 0.3 * (inner - bg)
    reach = 3 * box
    top = np.flatnonzero(raw[max(0, a - reach) : min(n, a + reach)] > thr)
    if top.size:
        a = max(0, a - reach) + int(top[0])
    lo = max(0, b - reach)
    bottom = np.flatnonzero(raw[lo : min(n, b + reach)] > thr)
    if bottom.size:
        b = lo + int(bottom[-1]) + 1
    return (a, b) if b - a > 2 * box else None


def trim_soft_edges(light: np.ndarray, profile: np.ndarray, lit: tuple[int, int], row0: int,
                    rows_per_chip: float, esr: float, keep: float = SOFT_EDGE_KEEP,
                    reach_chips: float = 2.0) -> tuple[int, int]:
    """``lit`` less the rows at each end where the source's light has not reached ``keep`` of its
    fall-off profile: the roll-off of a soft edge (a diffuser's rim, a defocused lamp).

    ``light``: the ROI's per-row light (averaged over the frames seen so far; the first frame's alone
    at first), less the background; ``profile``: its fall-off fit to the lit rows
    (:func:`falloff_profile` with ``lit``), which is smooth and cannot follow a roll-off a few rows
    wide; ``row0``: the frame row of ``light[0]``; ``lit``: frame rows.  Those rows would reach the
    equalizers scaled wrongly (a row at half light reads as a row of mostly dark chips), and ``mlse``,
    whose channel has no such rows, then decides the last bits of a packet that ends there wrongly
    (benchmarks/other_camera.py).  Left out of the lit rows, their chips are still seen by the lit rows
    whose windows reach them.  Only with an exposure of at least one bit (ESR >= 2): a row then
    integrates whole Manchester bits, so its level (averaged over frames, and mostly even in one frame)
    is the source's light, not the data; a shorter exposure's rows are too data-dependent to tell a
    roll-off by one row.  At most ``reach_chips`` chips come off each end; a hard edge (occ-sim's)
    loses nothing once the level is averaged, and at most those chips in the first frames.
    """
    if esr < 2.0 or lit[1] - lit[0] < 4 * reach_chips * rows_per_chip:
        return lit
    reach = int(np.ceil(reach_chips * rows_per_chip))
    lo, hi = lit[0] - row0, lit[1] - row0
    q = light / profile
    top = np.flatnonzero(q[lo : lo + reach] >= keep)
    bottom = np.flatnonzero(q[max(lo, hi - reach) : hi][::-1] >= keep)
    return (lit[0] + (int(top[0]) if top.size else reach), lit[1] - (int(bottom[0]) if bottom.size else reach))


def falloff_profile(level: np.ndarray, rows_per_chip: float, degree: int,
                    lit: tuple[int, int] | None = None) -> np.ndarray:
    """Smooth per-row light level (polynomial fit of the 8-chip mean), strictly positive.

    ``lit``: fit to these rows of ``level`` only (a source's rows less its soft edges,
    :func:`trim_soft_edges`), their 8-chip mean taken over them alone; without it the fit takes the
    middle of ``level``, whose 8-chip mean near the ends mixes in the dark rows around the source.
    """
    box = max(3, int(round(8 * rows_per_chip)))
    n = len(level)
    if lit is not None and lit[1] - lit[0] > 2 * box:
        lo, hi = max(0, int(lit[0])), min(n, int(lit[1]))
        deg = int(min(degree, max(0, (hi - lo) // (4 * box))))
        vander, pinv = _polyfit_over(n, lo, hi, deg)
        fit = vander @ (pinv @ _box(level[lo:hi], box))
    else:
        # ignore the ramps at the ends, where the box average mixes in dark rows
        lo, hi = (box // 2, n - box // 2) if n > 2 * box else (0, n)
        deg = int(min(degree, max(0, n // (4 * box))))
        vander, pinv = _polyfit_over(n, lo, hi, deg)
        fit = vander @ (pinv @ _box(level, box)[lo:hi])
    floor = 0.2 * max(float(np.max(fit)), 1e-6)
    return np.maximum(fit, floor)


@functools.lru_cache(maxsize=16)
def _polyfit_over(n: int, lo: int, hi: int, deg: int) -> tuple[np.ndarray, np.ndarray]:
    """(V, P): ``V @ (P @ y)`` is the least-squares polynomial of degree ``deg`` fitted to ``y`` on rows
    ``lo:hi`` (x from -1 to 1 over the ``n`` rows), evaluated at every row.  Fixed per ROI height and
    lit rows, so cached."""
    vander = np.polynomial.polynomial.polyvander(np.linspace(-1.0, 1.0, n), deg)
    pinv = np.linalg.pinv(vander[lo:hi])
    vander.setflags(write=False)
    pinv.setflags(write=False)
    return vander, pinv


# -- the stage ---------------------------------------------------------------

class Preprocessor:
    """Turns frames into :class:`RoiSignal` for the equalizers; keeps the ROI between frames."""

    def __init__(self, scene: SceneInfo, config: PreprocessConfig | None = None):
        self.scene = scene
        self.config = config or PreprocessConfig()
        self.linearize = Linearizer(scene)
        self._col0: int | None = self.config.column_offset
        self._modulated = False
        self._frames_since_search = 0
        self._same_found = 0  # consecutive searches that found the columns already in use
        self._level: np.ndarray | None = None  # per-row light level in the ROI columns, averaged over frames
        self._level_frames = 0
        self._level_key: tuple | None = None
        self._level_complete = False  # self._level holds a finite value for every row
        self._geometry: tuple | None = None  # (col0, lit, bg, profile, lit less soft edges) last fitted
        self._geometry_age = 0
        self.ambient = AmbientPattern(self.config.ambient)
        self.flicker = FlickerFit(self.config.flicker)
        self.activity = ActivityCheck(self.config.activity)
        self.binning = ColumnBinning(self.config.binning)
        self.planes = PlaneChoice(scene.channel, self.config.planes)
        self._primed: set[int] = set()  # frames already in the ambient average (prime)
        self._ambient_last: tuple[tuple, AmbientCorrection] | None = None  # the last frame's correction

    def _average_level(self, level: np.ndarray, col0: int, complete: bool = False) -> tuple[np.ndarray, int]:
        """The source's light profile averaged over recent frames (data and noise average out).

        ``complete``: the caller knows every value of ``level`` is finite.
        """
        key = (col0, level.shape)
        if self._level is None or self._level_key != key:
            self._level, self._level_frames, self._level_key = level.copy(), 0, key
            self._level_complete = False
        self._level_frames += 1
        a = max(1.0 / self._level_frames, 1.0 / self.config.level_memory)
        if self._level_complete and complete:  # every row seen and finite: a plain running average
            self._level *= 1 - a
            self._level += a * level
            return self._level, self._level_frames
        ok = np.isfinite(level)
        fresh = ok & ~np.isfinite(self._level)  # rows unseen so far take the new value
        self._level[fresh] = level[fresh]
        self._level[ok] = (1 - a) * self._level[ok] + a * level[ok]
        self._level_complete = bool(np.isfinite(self._level).all())
        return self._level, self._level_frames

    def prime(self, frames: list[Frame], links: list[LinkParams] | None = None) -> int:
        """Fill the ambient pattern's average from ``frames`` before they are processed (the daemon holds a
        stream's first frames for this: without it, the first frames of a scene with a strong pattern have
        no average to take out), and the light profile's average.  The frames go through a copy of this
        preprocessor, and only where a pattern stood out in them are those averages kept, or the light
        profile's alone where the room light's flicker was taken out of most of them (else nothing
        changes); when the frames are processed afterwards the ambient average does not count them again.
        Returns the frames the ambient average took (0: no pattern kept)."""
        if not (self.config.ambient.enabled or self.config.flicker.enabled or self.config.activity.enabled) or not frames:
            return 0
        def run(binning: ColumnBinning | None) -> tuple[Preprocessor, list[int], int]:
            probe = copy.deepcopy(self)
            if binning is not None:
                probe.binning = copy.deepcopy(binning)
            added: list[int] = []  # the frames in the probe's average (it starts again if the ROI jumps)
            flickered = 0  # held frames whose mains flicker the probe took out
            for k, frame in enumerate(frames):
                before = probe.ambient.frames_seen
                probe.process(frame, links[k] if links else None)
                flickered += probe.flicker.last is not None
                now = probe.ambient.frames_seen
                if now == before + 1:
                    added.append(frame.index)
                elif now < before:
                    added = [frame.index] if now == 1 else []
            return probe, added, flickered

        probe, added, flickered = run(None)
        if probe.binning.factor > 1 and probe.binning.factor != self.binning.factor:
            # the column binning started during the held frames, and restarted the averages there: the held
            # frames again, binned from the first (binning.py)
            probe, added, flickered = run(probe.binning)
        if not probe.activity.open:  # a source not sending in the held frames: they are not decoded either
            self.activity = probe.activity
        self.binning = probe.binning  # the held frames' SNR and the source's columns, as the averages below
        self.planes = probe.planes  # and their colour plane (the averages below are that plane's)
        pattern = self.config.ambient.enabled and probe.ambient.acting
        # room light flickering in most held frames: one frame's level carries the flicker, and the fall-off
        # fitted to it follows part of it (by up to 28 % on the other camera model's first frames, where
        # packets were lost), while the held frames' average has it averaged out
        flicker = 2 * flickered >= len(frames)
        if not pattern and not flicker:  # neither in the held frames: they decode as they would have
            return 0
        if pattern:
            self.ambient = probe.ambient
            self._primed = set(added)
        # the light profile's average: the first frames' lit rows and fall-off then come from the held
        # frames' average, as later frames' do, not from one frame's level (which the ambient pattern
        # would be measured against, and which carries that frame's flicker)
        self._level, self._level_frames, self._level_key = probe._level, probe._level_frames, probe._level_key
        self._level_complete = probe._level_complete
        return len(added) if pattern else 0

    def _restart_averages(self) -> None:
        """Another colour plane, from the frame that chose it on: its light differs from the last one's, so the
        averages over frames (the light profile, a static pattern, the flicker) and the fitted geometry start
        again, and the binning is decided again on its SNR.  The columns and the activity verdict stand (the same source
        sends the same data in every plane)."""
        self._level, self._level_key, self._level_frames, self._level_complete = None, None, 0, False
        self._geometry = None
        self.ambient = AmbientPattern(self.config.ambient)
        self.flicker = FlickerFit(self.config.flicker)
        self._ambient_last = None
        self.binning.decide_next()

    def _noise_snr_db(self, roi: RoiSignal) -> float | None:
        """The ROI's SNR with the noise read from frame to frame (the activity check's), so that a static texture
        over the source, which differs between columns, does not count as noise as it does in auto's reading
        (receiver/frontend/snr.py); that reading where there is none yet."""
        var = self.activity.noise_var
        if var is None or not var > 0:
            return estimate_snr_db(roi)
        lo, hi = roi.lit if roi.lit is not None else (0, roi.pixels.shape[0])
        x = roi.pixels[lo:hi]
        power = float(np.vdot(x, x)) / max(x.size, 1) - var
        return 10.0 * math.log10(power / var) if power > 0 else None

    def _search_columns(self, plane: np.ndarray, prefer: int | None = None) -> tuple[int, bool]:
        cfg = self.config
        m = cfg.columns
        h, w = plane.shape
        stride = cfg.column_stride if w >= 16 * m else 1
        coarse = self.linearize(plane[:, ::stride])
        if not self.linearize.always_finite(plane.dtype):
            coarse = np.nan_to_num(coarse)
        if prefer is not None and not 0 <= prefer <= w - m:
            prefer = None
        c0, modulated, _ = find_columns(coarse, m, stride, cfg.modulation_z, prefer, STAY_MODULATED)
        if prefer is not None and c0 == prefer:
            return c0, modulated  # the columns in use are still (nearly) the best: stay
        lo = max(0, c0 - 2 * stride)
        hi = min(w, c0 + m + 2 * stride)
        strip = np.nan_to_num(self.linearize(plane[:, lo:hi]))
        if strip.shape[1] > m:
            c0 = lo + refine_columns(strip, m)
        return int(min(max(c0, 0), w - m)), modulated

    def process(self, frame: Frame, link: LinkParams | None = None) -> PreprocessResult:
        cfg = self.config
        link = link or self.scene.link
        plane = select_plane(frame.image, self.planes.current, frame.colours)
        if plane.ndim != 2:
            raise PreprocessError(f"frame {frame.index}: expected a 2-D plane, got shape {plane.shape}")
        h, w = plane.shape
        m = cfg.columns
        warnings: list[str] = []
        if w < m or h < 2:
            return PreprocessResult(None, warnings=[f"{w}x{h} is too small for a {m}-column ROI"])

        # search again every ``redetect_every`` frames; sooner (every 5) while no source is established
        # (a modulated one, or the same columns found twice running), since a source may appear, but
        # not every frame: the search is the costly step
        every = cfg.redetect_every if (self._modulated or self._same_found >= 1) else min(5, cfg.redetect_every)
        if cfg.column_offset is None and (self._col0 is None or self._frames_since_search >= every):
            before = self._col0
            self._col0, self._modulated = self._search_columns(plane, prefer=before)
            near = before is not None and abs(self._col0 - before) <= max(cfg.column_stride, 2)
            self._same_found = self._same_found + 1 if near else 0
            self._frames_since_search = 0
        self._frames_since_search += 1
        col0 = int(min(self._col0 or 0, w - m))

        pixels = self.binning.pixels(plane, col0, m, self.linearize)
        ident = self.binning.key(col0)  # what the averages over frames are kept for: these columns, so binned
        if self.linearize.always_finite(plane.dtype):
            bad_rows = np.zeros(h, dtype=bool)
        else:
            finite = np.isfinite(pixels)
            bad_rows = ~finite.all(axis=1)
        any_bad = bool(bad_rows.any())
        if any_bad:
            warnings.append(f"{int(bad_rows.sum())} rows hold NaN or inf; they are ignored")
            pixels = np.where(finite, pixels, 0.0).astype(np.float32)
        level = row_means(pixels)
        hot = repair_outlier_rows(pixels, level=level, rows_per_chip=link.rows_per_chip)
        if hot.size:
            warnings.append(f"{hot.size} outlying row(s) repaired (hot or dead rows): {hot[:5].tolist()}")
        usable = np.where(bad_rows, np.nan, level) if any_bad else level  # NaN where a row is unusable
        avg, n_avg = self._average_level(usable, ident, complete=not any_bad)
        geo = self._geometry
        reuse = (geo is not None and geo[0] == ident and n_avg >= 4 and self._geometry_age < cfg.geometry_every
                 and not any_bad)
        if reuse:
            assert geo is not None
            _, lit, bg, profile, _ = geo
            ref = _mean(avg[lit[0] : lit[1]]) - bg
            if _mean(level[lit[0] : lit[1]]) - bg < 0.5 * ref:
                reuse = False  # the source dimmed or went dark: fit again
        if reuse:
            self._geometry_age += 1
        else:
            lit = find_lit_rows(avg, link.rows_per_chip, cfg.min_contrast, box_chips=8.0 if n_avg < 4 else 2.0)
            if lit is not None and n_avg > 1 and find_lit_rows(level, link.rows_per_chip, cfg.min_contrast) is None:
                lit = None  # the source went dark in this frame
            self._geometry = None
        if lit is None:
            warnings.append(f"no lit source found in columns {col0}..{col0 + m - 1}")
            self._modulated = False
            self._same_found = 0
            return PreprocessResult(None, col0=col0, warnings=warnings)
        # widen by two chips on each side: the source's edge rows may have shown only dark chips
        # lately, and a packet ending in dark chips must not be cut off (a dark chip reads as 0 either way)
        pad = int(np.ceil(2 * link.rows_per_chip))
        a, b = max(0, lit[0] - pad), min(h, lit[1] + pad)
        roi_pixels = pixels[a:b]
        valid = ~bad_rows[a:b]
        sat = np.count_nonzero(roi_pixels >= cfg.saturation_level) / max(roi_pixels.size, 1)
        if sat > 0.01:
            warnings.append(f"{100 * sat:.0f} % of the source's pixels are saturated")
        # the rows at full scale (half their columns saturated): their light is at least what they read
        # (planes.py); a binned column is a mean, so its own columns tell whether a row clips.  Under 0.5 % of
        # the pixels saturated, under 1 % of the rows can clip: they are read as they are (noise over a bright
        # source's peaks, in scattered pixels, is the usual cause), and the frame is spared the count
        counts = None  # per row, its own columns at full scale (counted once for both rules below)
        if sat > 0.005 or self.binning.factor > 1:
            own_px = roi_pixels if self.binning.factor == 1 else self.linearize(plane[a:b, col0 : col0 + m])
            counts = clipped_counts(own_px, cfg.saturation_level)
        clip_rows = clipping(counts, m)
        if self.planes.active(frame.image):  # the plane in use clipping: another one (planes.py)
            # by the plane choice's rule (whole rows at full scale; planes.PLANE_SHARE), not the censored rows'
            clipped = clipped_share(counts, m)
            if self.planes.due(clipped):
                # every 4th row: some 250 rows of 16 pixels a plane tell the shares and the light (a third the cost)
                look = self.planes.read(frame.image, frame.colours, slice(a, b, 4), slice(col0, col0 + m),
                                        self.linearize, cfg.saturation_level)
                if self.planes.choose(look) is not None:  # this frame again, from the plane chosen
                    self._restart_averages()
                    return self.process(frame, link)
        if not reuse:
            lvl = avg[a:b].astype(np.float64) if n_avg >= 4 else level[a:b].astype(np.float64)
            known = np.isfinite(lvl) & valid
            if not known.all():
                idx = np.arange(b - a)
                lvl[~known] = np.interp(idx[~known], idx[known], lvl[known]) if known.any() else 0.0
            bg = percentiles(avg[np.isfinite(avg)], [1])[0] if np.isfinite(avg).any() else 0.0
            bg = min(bg, 0.9 * float(np.min(lvl))) if lvl.size else bg
            profile = falloff_profile(lvl - bg, link.rows_per_chip, cfg.falloff_degree)
            # the rows the equalizers and the decoder treat as lit: a soft edge's roll-off left out, told
            # from a fall-off fitted to the lit rows alone (the whole ROI's fit bends towards the dark rows
            # beside the source and hides a roll-off), from the first frame on (the first calibration
            # reads the first frames); the fall-off is then fitted to the trimmed rows
            lit_fit = falloff_profile(lvl - bg, link.rows_per_chip, cfg.falloff_degree, lit=(lit[0] - a, lit[1] - a))
            sharp = trim_soft_edges(lvl - bg, lit_fit, lit, a, link.rows_per_chip, link.esr)
            if sharp != lit:
                profile = falloff_profile(lvl - bg, link.rows_per_chip, cfg.falloff_degree,
                                          lit=(sharp[0] - a, sharp[1] - a))
            self._geometry, self._geometry_age = (ident, lit, bg, profile, sharp), 0
        else:
            assert geo is not None
            sharp = geo[4]
        comp = roi_pixels - np.float32(bg)
        comp /= profile.astype(np.float32)[:, None]
        # a static pattern over the source, from the frames before this one (ambient.py)
        trimmed = (sharp[0] - a, sharp[1] - a)  # the lit rows less soft edges, in ROI rows
        again = self._ambient_last is not None and self._ambient_last[0] == (frame.index, ident, a, comp.shape)
        if again:  # the same frame once more (a caller that runs the stages twice): the same correction,
            assert self._ambient_last is not None  # and the frame is not averaged twice
            amb = self._ambient_last[1]
        else:
            amb = self.ambient.correction(h, ident, a, trimmed, bg, profile)
            self._ambient_last = ((frame.index, ident, a, comp.shape), amb)
        if amb.offset is not None:
            comp -= amb.offset[:, None]
        # mains flicker of the ambient light, fitted in this frame (flicker.py)
        if not any_bad and self.flicker.due():  # (a frame with unusable rows is left as it is)
            y = (level[a:b] - bg) / profile  # the compensated ROI's column mean, without a pass over its pixels
            if amb.offset is not None:
                y -= amb.offset
            flick = self.flicker.fit(y, trimmed, a, link.row_period_us, link.rows_per_chip, columns=ident)
            if flick is not None:
                comp -= flick[:, None]
                # the ambient average takes the frame without its flicker: the flicker moves from frame to
                # frame, and in the rows' variance over frames it hid a static pattern from the gate (a
                # 15 % texture under full-depth flicker: the ratio stayed under 2, against 3.4-8.2 without)
                usable = usable.copy()
                usable[a:b] -= flick * profile
        if frame.index in self._primed:
            self._primed.discard(frame.index)
        elif not again:
            self.ambient.update(usable, ident, complete=not any_bad)
        if not valid.all():
            comp[~valid] = 1.0
        sending = self.activity.update(comp, a, trimmed, None if valid.all() else valid, link.rows_per_chip,
                                       key=(ident, m, self.planes.current))
        roi = RoiSignal(pixels=comp, row0=a, link=link, valid=valid, lit=trimmed, clipped=clip_rows)
        binned = self.binning.factor  # what this frame's ROI was made with
        if binned > 1 and self.binning.start_own_db is not None and self.activity.noise_var is not None:
            # the activity check's noise is read on this ROI's columns (it starts again when they change)
            self.binning.settle_gain(self._noise_snr_db(roi))
        if self.binning.due():  # more columns in each of the ROI's while its SNR is low (binning.py)
            if self.binning.decide(self._noise_snr_db(roi), plane, col0, m, (a + trimmed[0], a + trimmed[1]),
                                   self.linearize, bg, link) and self.binning.factor > 1:
                # the gain the binning brings, read on this frame's two ROIs (the same reading for both)
                wide = self.binning.pixels(plane, col0, m, self.linearize)[a:b] - np.float32(bg)
                wide /= profile.astype(np.float32)[:, None]
                own, binned_snr = estimate_snr_db(roi), estimate_snr_db(RoiSignal(wide, a, link, lit=trimmed))
                if own is not None and binned_snr is not None:
                    self.binning.gain_db = max(0.0, binned_snr - own)
        return PreprocessResult(roi, col0=col0, lit=(a, b), warnings=warnings, modulated=self._modulated,
                                ambient=amb, flicker=self.flicker.last if self.flicker.acting else None,
                                sending=sending, activity=self.activity.pooled, binned=binned, plane=self.planes.current)
