"""Synthetic training windows for the scene-general CAE, from the project's own physics.

Every window is a different scene: rows per chip ``Npps`` uniform over a range (2.5-9: row
periods 10.5-38 us at the 94.5 us chip), ESR log-uniform (0.3-10), a camera-domain SNR uniform
(-5 to 40 dB, SPEC section 1: noise relative to the noiseless linear pixel, DC included), a
background (DC) level, a residual vertical fall-off, column gains.  Times are in chips.

pseudo-random bits -> Manchester chips (``receiver.phy.manchester`` convention) -> each row's
exposure integral at the true row grid (``receiver.phy.exposure.integrate_rows``) -> scene
(gain, DC, fall-off) -> AWGN (for ``column_blur`` of the windows correlated across columns) ->
the receiver's row resampling to the canonical 5 rows per chip (``receiver.frontend.resample``) -> 256-row window z-scored (``receiver.equalizers.windows``) ->
windows crossing a source's edge (``trainer.data.edge_augment``, loss masked on the dark rows).
The conditioning plane holds ``log10`` of the declared ESR, which for ``jitter_share`` of the
windows is off from the true one by up to ``esr_jitter`` (a wrong declared exposure).

The target is the chip level at the start of each canonical row's exposure (the convention of
every occ-rx model).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from receiver.equalizers.windows import zscore
from receiver.frontend import resample
from receiver.phy import exposure

from . import data

ROWS, COLS = 256, 16


@dataclass(frozen=True)
class SceneRanges:
    esr: tuple[float, float] = (0.3, 11.0)  # log-uniform: 28-1040 us at the 94.5 us chip
    rows_per_chip: tuple[float, float] = (2.5, 9.0)  # uniform, at the true row grid
    snr_db: tuple[float, float] = (-5.0, 40.0)  # camera domain, uniform
    esr_jitter: float = 0.2
    jitter_share: float = 0.5
    dc: tuple[float, float] = (0.0, 1.5)  # background relative to the LED's on-level, uniform
    falloff: float = 0.2  # max |linear| and |quadratic| gain change over a window
    column_gain_sd: float = 0.1
    edge_fraction: float = 0.4
    max_dark_rows: int = 60
    canonical: float = resample.CANONICAL_ROWS_PER_CHIP
    # share of windows whose noise is correlated across neighbouring columns, as a demosaic, an ISP
    # denoiser or JPEG leave it: a [a, 1 - 2a, a] blur along the columns (a uniform in 0..max_column_blur,
    # edges replicated, so each row's column sum and hence the effective SNR the receiver reads stay
    # what the sampled SNR says; receiver.frontend.snr)
    column_blur: float = 0.0
    max_column_blur: float = 0.25

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d: dict) -> "SceneRanges":
        return SceneRanges(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


def condition_value(esr) -> np.ndarray:
    """The conditioning plane's value for an ESR: ``log10(ESR)`` (float32)."""
    return np.log10(np.asarray(esr, dtype=np.float64)).astype(np.float32)


def manchester_chips(bits: np.ndarray) -> np.ndarray:
    """(..., n) data bits -> (..., 2n) chips, IEEE 802.3 (bit 0 = chips 1, 0): ``receiver.phy.manchester``."""
    from receiver.phy import manchester

    return manchester.encode(bits.reshape(-1, bits.shape[-1])).reshape(*bits.shape[:-1], 2 * bits.shape[-1])


def blur_columns(noise: np.ndarray, rng: np.random.Generator, share: float, max_a: float) -> np.ndarray:
    """(n, rows, cols) noise -> the same with ``share`` of the windows blurred [a, 1 - 2a, a] along the
    columns (a uniform in 0..``max_a``, edge columns replicated: every row keeps its column sum)."""
    n = len(noise)
    a = np.where(rng.random(n) < share, rng.uniform(0.0, max_a, size=n), 0.0).astype(np.float32)[:, None, None]
    left = np.concatenate([noise[:, :, :1], noise[:, :, :-1]], axis=2)
    right = np.concatenate([noise[:, :, 1:], noise[:, :, -1:]], axis=2)
    return (1 - 2 * a) * noise + a * (left + right)


def generate(ranges: SceneRanges, n: int, seed: int = 0, return_meta: bool = False):
    """``n`` windows: x (n, 2, 256, 16) float32, target (n, 1, 256, 1), loss mask (n, 1, 256, 1)."""
    rng = np.random.default_rng(seed)
    k_can = ranges.canonical
    npps = rng.uniform(*ranges.rows_per_chip, size=n)
    ratio = npps / k_can  # source rows per canonical sample
    esr = np.exp(rng.uniform(math.log(ranges.esr[0]), math.log(ranges.esr[1]), size=n))
    n_src = int(math.ceil((ROWS - 1) * ranges.rows_per_chip[1] / k_can + ranges.rows_per_chip[1] / k_can)) + 4
    offset = rng.uniform(0.0, 1.0, size=n)  # chip phase of source row 0
    row_t = offset[:, None] + np.arange(n_src)[None, :] / npps[:, None]  # exposure starts, chips
    n_chips = int(math.ceil(float((row_t[:, -1] + esr).max()))) + 2
    bits = rng.integers(0, 2, size=(n, (n_chips + 1) // 2), dtype=np.uint8)
    chips = manchester_chips(bits)[:, :n_chips].astype(np.float64)
    raw = exposure.integrate_rows(chips, 0.0, 1.0, row_t, esr[:, None])  # (n, n_src) linear, 0..1

    # the scene: background, residual fall-off over the window, column gains
    dc = rng.uniform(*ranges.dc, size=(n, 1))
    u = np.linspace(-1.0, 1.0, n_src)[None, :]
    lin, quad = rng.uniform(-1, 1, (2, n, 1)) * ranges.falloff
    fall = 1.0 + lin * u + quad * (u * u - 1 / 3)
    s = (raw + dc) * fall  # (n, n_src)
    gains = 1.0 + ranges.column_gain_sd * rng.standard_normal((n, 1, COLS))
    snr = rng.uniform(*ranges.snr_db, size=n)
    clean = s.astype(np.float32)[:, :, None] * gains.astype(np.float32)  # (n, n_src, 16)
    sigma = np.sqrt(np.mean(clean**2, axis=(1, 2)) / 10 ** (snr / 10)).astype(np.float32)
    img = rng.standard_normal(clean.shape, dtype=np.float32)
    img *= sigma[:, None, None]
    if ranges.column_blur > 0:  # its own stream: the windows of column_blur = 0 stay as they were
        img = blur_columns(img, np.random.default_rng([seed, 0xB1]), ranges.column_blur, ranges.max_column_blur)
    img += clean

    # the receiver's resampling to the canonical grid, from a random fractional start row
    start = rng.uniform(0.0, 1.0, size=n)
    pos = start[:, None] + np.arange(ROWS)[None, :] * ratio[:, None]
    idx, w = resample.taps(n_src, pos, ratio[:, None])
    win = resample.apply(img, idx, w)  # (n, 256, 16)
    x = zscore(win[:, None])  # (n, 1, 256, 16)
    x, mask = data.edge_augment(x, rng, ranges.edge_fraction, ranges.max_dark_rows)

    t_can = offset[:, None] + pos / npps[:, None]  # exposure start of each canonical row, chips
    target = np.take_along_axis(chips, np.clip(np.floor(t_can).astype(np.int64), 0, n_chips - 1), axis=1)

    jit = np.where(rng.random(n) < ranges.jitter_share,
                   rng.uniform(1 - ranges.esr_jitter, 1 + ranges.esr_jitter, size=n), 1.0)
    cond = condition_value(esr * jit)
    out = np.empty((n, 2, ROWS, COLS), np.float32)
    out[:, 0] = x[:, 0]
    out[:, 1] = cond[:, None, None]
    y = target.astype(np.float32)[:, None, :, None]
    if return_meta:
        return out, y, mask, {"esr": esr, "rows_per_chip": npps, "snr_db": snr, "esr_declared": esr * jit,
                              "chip_time": t_can}  # (n, 256): each canonical row's exposure start, in chips
    return out, y, mask
