"""Training data around the paper's generator: z-scoring, splits, chip truth.

``trainer.generator.generate`` makes the (input, target) pairs; this module
adds what training and the model checks need: the pairs z-scored per window
(``receiver.equalizers.windows.zscore``, the receiver's own function, so
training and inference normalise identically), a reproducible train/validation split, the ground-truth chips and their row
boundaries for each generated window (to score hard chip decisions), and the
edge augmentation (windows that cross a source's edge, loss masked on the dark rows).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from receiver.equalizers.windows import zscore
from receiver.phy.link import LinkParams

from . import generator
from .generator import GeneratorConfig


def make_config(
    exposure_us: float,
    row_period_us: float = 18.904,
    symbol_us: float = 94.5,
    snr_db: tuple[float, float] = (0.0, 40.0),
    snr_domain: str = "camera",
) -> GeneratorConfig:
    link = LinkParams(row_period_us=row_period_us, exposure_us=exposure_us, symbol_us=symbol_us)
    return GeneratorConfig(link=link, snr_db=(float(snr_db[0]), float(snr_db[1])), snr_domain=snr_domain)


@dataclass
class Split:
    x_train: np.ndarray
    y_train: np.ndarray
    x_val: np.ndarray
    y_val: np.ndarray


def make_split(cfg: GeneratorConfig, pairs: int, val_fraction: float = 0.1, seed: int = 0,
               chunk: int = 4000) -> Split:
    """``pairs`` z-scored pairs, the last ``val_fraction`` of them held out for validation.

    Generated in chunks (seed, seed+1, ...) to bound peak memory; the result
    depends only on (cfg, pairs, seed, chunk).
    """
    if pairs < 2:
        raise ValueError(f"need at least 2 pairs, got {pairs}")
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    xs, ys = [], []
    done, k = 0, 0
    while done < pairs:
        n = min(chunk, pairs - done)
        x, y = generator.generate(cfg, n, seed=seed * 100_003 + k)
        xs.append(zscore(x))
        ys.append(y)
        done += n
        k += 1
    x = np.concatenate(xs)
    y = np.concatenate(ys)
    n_val = max(1, int(round(pairs * val_fraction)))
    return Split(x[:-n_val], y[:-n_val], x[-n_val:], y[-n_val:])


@dataclass
class ChipTruth:
    """For each window: its chips (0/1) and each chip's row span within the window.

    ``chip_rows[b, k] = (first_row, end_row)`` (end exclusive) of the rows whose
    exposure starts inside chip ``k`` (the target convention); ``inside[b, k]``
    says the chip starts and ends within the window's rows.
    """

    chips: np.ndarray  # (n, n_chips) uint8
    first_row: np.ndarray  # (n, n_chips) float64: fractional row where chip k begins
    rows_per_chip: float
    inside: np.ndarray  # (n, n_chips) bool


def generate_with_truth(cfg: GeneratorConfig, n: int, seed: int = 0):
    """``generate(cfg, n, seed)`` plus the chips and their row positions for each window.

    Reproduces the generator's draws with the same seed (its waveform helper
    draws the bits and the start offset first), so the truth matches X, Y exactly.
    """
    x, y = generator.generate(cfg, n, seed)
    rng = np.random.default_rng(seed)
    chips, row_starts, sym = generator.waveforms(cfg, n, rng)
    ts = cfg.ticks[0]
    offset = row_starts[:, :1]  # ticks: start of row 0 relative to chip 0
    n_chips = chips.shape[1]
    starts_ticks = sym * np.arange(n_chips)[None, :] - offset  # chip k begins, relative to row 0
    first_row = starts_ticks / ts
    end_row = (starts_ticks + sym) / ts
    inside = (first_row >= 0) & (end_row <= cfg.rows)
    truth = ChipTruth(chips.astype(np.uint8), first_row, sym / ts, inside)
    return x, y, truth


def chip_decisions(out: np.ndarray, truth: ChipTruth, central: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Hard chip decisions from model outputs (n, 1, rows, cols).

    Each chip is decided from the mean output over the rows whose exposure starts
    in the central ``central`` fraction of the chip (averaged over columns).
    Returns (decided chips, their true values) for chips wholly inside the window.
    """
    prof = np.asarray(out, dtype=np.float64).reshape(out.shape[0], out.shape[-2], -1).mean(axis=2)  # (n, rows)
    rows = np.arange(prof.shape[1])[None, None, :]
    margin = (1 - central) / 2 * truth.rows_per_chip
    lo = truth.first_row[:, :, None] + margin
    hi = truth.first_row[:, :, None] + truth.rows_per_chip - margin
    mask = (rows >= lo) & (rows < hi)  # (n, n_chips, rows)
    cnt = mask.sum(axis=2)
    mean = (mask * prof[:, None, :]).sum(axis=2) / np.maximum(cnt, 1)
    keep = truth.inside & (cnt > 0)
    return (mean[keep] > 0.5).astype(np.uint8), truth.chips[keep]


def edge_augment(x: np.ndarray, rng: np.random.Generator, fraction: float, max_rows: int):
    """Windows that cross the edge of the lit rows, as the receiver's ROI windows do at a source's ends.

    For ``fraction`` of the windows, 1..``max_rows`` rows at the top or the bottom
    are replaced by a dark level (below the window's minimum) plus the window's
    noise, and the window is z-scored again.  Returns (x, mask), mask (n, 1, rows, 1)
    float32: the loss is taken only where it is 1 (no chip can be recovered from
    dark rows).  The paper's generator has no such windows; without them the 1-D
    model's wide receptive field lets the dark rows spoil the last chips before an
    edge.  ``rng.random(len(x))`` is drawn even when ``fraction`` is 0, so the draw
    order (and with it the batch order of later epochs) does not depend on it.
    """
    x = x.copy()
    mask = np.ones((x.shape[0], 1, x.shape[2], 1), np.float32)
    pick = np.nonzero(rng.random(len(x)) < fraction)[0]
    for i in pick:
        k = int(rng.integers(1, max_rows + 1))
        w = x[i, 0]
        noise = np.std(np.diff(w, axis=1)) / np.sqrt(2)
        dark = w.min() - rng.uniform(0.0, 0.5) * (w.max() - w.min())
        rows = slice(0, k) if rng.random() < 0.5 else slice(w.shape[0] - k, w.shape[0])
        w[rows] = dark + noise * rng.standard_normal(w[rows].shape)
        mask[i, 0, rows] = 0.0
    if len(pick):
        x[pick] = zscore(x[pick])
    return x, mask
