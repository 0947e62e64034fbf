"""The paper's synthetic training generator (Section 4.1), vectorised numpy.

pseudo-random bits -> Manchester chips -> clock ticks (100 ns) -> random start
offset uniform over one chip -> moving average over the exposure's ticks ->
sampled every Ts -> min-max normalised -> compressed by 0.5 -> repeated over the
columns -> AWGN.  The target image is the same chips seen with the shortest
exposure the tick allows (one tick), without normalisation, compression or noise.

The moving average is :func:`receiver.phy.exposure.integrate_rows` evaluated at whole
ticks, which is exactly the tick-domain moving average.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from receiver.phy import exposure, manchester
from receiver.phy.link import LinkParams

SNR_DOMAINS = ("normalised", "camera")


@dataclass(frozen=True)
class GeneratorConfig:
    link: LinkParams = LinkParams()
    rows: int = 256
    cols: int = 16
    tick_us: float = 0.1
    snr_db: tuple[float, float] = (30.0, 30.0)  # uniform range, per image
    snr_domain: str = "normalised"  # the paper adds noise after normalisation
    compression: float = 0.5

    def __post_init__(self) -> None:
        if self.snr_domain not in SNR_DOMAINS:
            raise ValueError(f"snr_domain must be one of {SNR_DOMAINS}, got {self.snr_domain!r}")
        if self.rows <= 0 or self.cols <= 0:
            raise ValueError("rows and cols must be positive")
        lo, hi = self.snr_db
        if lo > hi:
            raise ValueError(f"snr_db range {self.snr_db} is reversed")

    @property
    def ticks(self) -> tuple[int, int, int]:
        """(row period, chip, exposure) in whole ticks."""
        t = self.tick_us
        ts = max(1, round(self.link.row_period_us / t))
        sym = max(1, round(self.link.symbol_us / t))
        exp = max(1, round(self.link.exposure_us / t))
        return ts, sym, exp


def waveforms(cfg: GeneratorConfig, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
    """The draws behind ``n`` windows: (chips (n, 2 * bits) as float, each row's start in ticks (n, rows),
    ticks per chip).  ``generate`` and ``trainer.data.generate_with_truth`` draw through it, in this order."""
    ts, sym, exp = cfg.ticks
    span = cfg.rows * ts + exp + sym
    n_bits = -(-span // (2 * sym)) + 1
    bits = rng.integers(0, 2, size=(n, n_bits), dtype=np.uint8)
    chips = manchester.encode(bits).reshape(n, 2 * n_bits)  # each row of the batch its own chips
    offset = rng.integers(0, sym, size=(n, 1))
    row_starts = offset + ts * np.arange(cfg.rows)[None, :]
    return chips.astype(np.float64), row_starts.astype(np.float64), sym


def generate(cfg: GeneratorConfig, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Make ``n`` (input, target) pairs, each (n, 1, rows, cols) float32."""
    rng = np.random.default_rng(seed)
    ts, sym, exp = cfg.ticks
    chips, row_starts, _ = waveforms(cfg, n, rng)
    raw = exposure.integrate_rows(chips, 0.0, sym, row_starts, exp)  # (n, rows), linear light 0..1
    target = exposure.integrate_rows(chips, 0.0, sym, row_starts, 1.0)

    lo = raw.min(axis=1, keepdims=True)
    hi = raw.max(axis=1, keepdims=True)
    span = np.where(hi - lo > 1e-12, hi - lo, 1.0)
    x = (raw - lo) / span * cfg.compression

    snr = rng.uniform(cfg.snr_db[0], cfg.snr_db[1], size=(n, 1))
    if cfg.snr_domain == "normalised":
        sigma = np.sqrt(np.mean(x**2, axis=1, keepdims=True) / 10 ** (snr / 10))
    else:  # camera domain (docs/spec.md section 1): noise relative to the raw linear signal, DC included
        sigma_cam = np.sqrt(np.mean(raw**2, axis=1, keepdims=True) / 10 ** (snr / 10))
        sigma = sigma_cam * cfg.compression / span
    img = rng.standard_normal((n, cfg.rows, cfg.cols), dtype=np.float32)
    img *= sigma.astype(np.float32)[:, :, None]
    img += x.astype(np.float32)[:, :, None]
    tgt = np.broadcast_to(target.astype(np.float32)[:, None, :, None], (n, 1, cfg.rows, cfg.cols)).copy()
    return img[:, None], tgt


