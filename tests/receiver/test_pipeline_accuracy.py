"""Decode-pipeline accuracy on occ-sim captures (issue 4), with stated bit counts.

The scene is the paper's: 444 us exposure (ESR 4.7), sRGB gamma, 8-bit, 20 dB
camera-domain SNR.  The source fills 94 % of the height so that most frames
hold a whole packet; the capture keeps 64 columns around it.
"""

from __future__ import annotations

import pytest

from receiver.phy.link import LinkParams
from receiver.equalizers.models import available_models
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, simulate_frames
from receiver.tools.scoring import score_packets

MIN_BITS = 20_000


def _has_model(topology: str, exposure: float) -> bool:
    return any(m.topology == topology and abs(m.exposure_us - exposure) < 1 for m in available_models())


def run(cfg: SimConfig, n_frames: int, equalizer: str, **kw):
    frames = list(simulate_frames(cfg, n_frames))
    dec = FrameDecoder(cfg.scene(), equalizer=equalizer, **kw)
    truth, got = [], []
    for frame, tr in frames:
        res = dec.decode(frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
    return score_packets(truth, got), got


@pytest.fixture(scope="module")
def scene_444():
    cfg = SimConfig(
        link=LinkParams(exposure_us=444.0), snr_db=20.0, gamma="srgb", bit_depth=8,
        source_rows=(0.03, 0.97), seed=11,
    ).keep_columns(64)
    return cfg, list(simulate_frames(cfg, 760))


@pytest.mark.skipif(not _has_model("cae2", 444.0), reason="the shipped 444 us cae2 model is missing")
# the per-exposure cae1d-lite-int8: the scene-general `cae` is validated only up to ESR 3.3 (docs/training.md)
@pytest.mark.parametrize("equalizer", ["cae1d-lite-int8", "cae2"])
def test_cae_444us_20db_ber_below_1e4_and_plain_clearly_worse(scene_444, equalizer):
    cfg, frames = scene_444
    results = {}
    for eq in (equalizer, "none"):
        dec = FrameDecoder(cfg.scene(), equalizer=eq)
        truth, got = [], []
        for frame, tr in frames:
            truth += tr
            got += [p.to_dict() for p in dec.decode(frame).packets]
        results[eq] = score_packets(truth, got)
    cae, plain = results[equalizer], results["none"]
    print(f"{equalizer}: {cae.describe()}; none: {plain.describe()}")
    assert cae.bits >= MIN_BITS, f"only {cae.bits} data bits simulated"
    assert cae.ber <= 1e-4, f"CAE BER {cae.describe()}, missed {cae.missed} of {cae.packets}"
    assert cae.false_packets == 0
    # the plain equalizer cannot undo ESR 4.7: at least 100x worse (it misses most packets)
    assert plain.bits == cae.bits
    assert plain.ber >= 100 * max(cae.ber, 1.0 / cae.bits), plain.describe()


@pytest.mark.parametrize("exposure", [94.5, 161.0])
def test_plain_equalizer_decodes_short_exposures(exposure):
    """Below ESR 2 there is little ISI and standardise-and-threshold suffices (a sanity check of sync and decoding)."""
    cfg = SimConfig(link=LinkParams(exposure_us=exposure), snr_db=25.0, source_rows=(0.03, 0.97), seed=5).keep_columns(48)
    score, _ = run(cfg, 60, "none")
    assert score.bits >= 1000
    assert score.errors == 0, score.describe()
    assert score.false_packets == 0


@pytest.mark.skipif(not _has_model("cae2", 444.0), reason="the shipped 444 us cae2 model is missing")
def test_packets_carry_spec_fields_and_rows_match_truth(scene_444):
    cfg, frames = scene_444
    # the per-exposure cae1d-lite-int8: the scene-general `cae` is validated only up to ESR 3.3 (docs/training.md)
    dec = FrameDecoder(cfg.scene(), equalizer="cae1d-lite-int8")
    seen = 0
    for frame, truth in frames[:60]:
        res = dec.decode(frame)
        for t in truth:
            match = [p for p in res.packets if abs(p.row_exact - t["row"]) < 1.0]
            assert match, f"frame {frame.index}: packet at row {t['row']:.1f} not decoded within one row"
            p = match[0]
            d = p.to_dict()
            assert set(d) >= {"frame", "row", "data_bits", "data_hex", "timestamp_ns", "score"}
            assert d["data_bits"] == t["data_bits"]
            assert int(d["data_hex"], 16) >> 6 == int(t["data_bits"], 2)  # 42 bits, padded to 48
            assert 0.0 < d["score"] <= 1.0
            assert d["frame"] == frame.index and d["timestamp_ns"] == frame.timestamp_ns
            seen += 1
    assert seen >= 20
