"""The SNR measured from the frames (receiver/frontend/snr.py) against occ-sim's SPEC-defined SNR."""

from __future__ import annotations

import numpy as np
import pytest

from receiver.frontend.preprocess import Preprocessor
from receiver.frontend.snr import estimate_snr_db
from receiver.phy.link import LinkParams
from receiver.tools.simulate import SimConfig, simulate_frames
from receiver.types import RoiSignal


@pytest.mark.parametrize("exposure_us, row_period_us", [(161.0, 18.904), (633.0, 13.361)])
@pytest.mark.parametrize("snr_db", [5.0, 15.0, 25.0])
def test_estimate_tracks_the_simulated_snr(exposure_us, row_period_us, snr_db):
    cfg = SimConfig(link=LinkParams(row_period_us, exposure_us), snr_db=snr_db, source_rows=(0.05, 0.95),
                    seed=8).keep_columns(32)
    pre = Preprocessor(cfg.scene())
    est = [estimate_snr_db(pre.process(f, cfg.scene().link).roi) for f, _ in simulate_frames(cfg, 6)]
    # measured on this generator: 0.6-1.0 dB low (the background is subtracted before the estimate)
    assert all(snr_db - 1.5 <= e <= snr_db + 0.3 for e in est), est


def test_estimate_refuses_what_it_cannot_tell():
    link = LinkParams()
    assert estimate_snr_db(RoiSignal(np.zeros((200, 16), np.float32), 0, link)) is None  # no signal, no noise
    assert estimate_snr_db(RoiSignal(np.ones((200, 1), np.float32), 0, link)) is None  # one column
    assert estimate_snr_db(RoiSignal(np.ones((10, 16), np.float32), 0, link)) is None  # too few rows
    px = np.random.default_rng(0).normal(1.0, 0.1, (300, 16)).astype(np.float32)
    px[5] = np.nan
    s = estimate_snr_db(RoiSignal(px, 0, link, lit=(0, 300)))
    assert s is not None and 19 < s < 21  # 1 / 0.01: 20 dB, the NaN row left out
