"""Numerical stability of the decode pipeline on hard cases (issue 4).

For each case: no crash, no NaN or inf in any stage's output, a warning where
the input is unusable, and no false packet where nothing was sent.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from receiver.phy.link import LinkParams
from receiver.equalizers.models import available_models
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, simulate_frames
from receiver.types import Frame, SceneInfo
from receiver.tools.scoring import score_packets

HAVE_CAE = any(m.topology == "cae2" for m in available_models())
# the per-exposure cae1d-lite-int8: the scene-general `cae` is validated only up to ESR 3.3 (docs/training.md)
EQUALIZERS = ["none", "mlse"] + (["cae1d-lite-int8"] if HAVE_CAE else [])


def exposure_for(equalizer: str) -> float:
    """A scene each equalizer is meant for: the plain one only copes with short exposures."""
    return 161.0 if equalizer == "none" else 444.0


def stages_finite(dec: FrameDecoder, frame: Frame):
    """Run the stages one by one and check every intermediate signal is finite."""
    link = dec.link_for(frame)
    pre = dec.preprocessor.process(frame, link)
    if pre.roi is not None:
        assert np.isfinite(pre.roi.pixels).all()
        eq, _ = dec.equalizer_for(link)
        out = eq.equalize(pre.roi)
        assert np.isfinite(out.values).all()
        assert out.values.shape == (pre.roi.rows,)
    res = dec.decode(frame)
    for p in res.packets:
        assert math.isfinite(p.score) and math.isfinite(p.row_exact)
    return pre, res


def scene(**kw) -> SceneInfo:
    base = dict(link=LinkParams(exposure_us=444.0), width=64, height=1080, gamma="srgb", channel="gray")
    base.update(kw)
    return SceneInfo(**base)


@pytest.mark.parametrize("equalizer", EQUALIZERS)
@pytest.mark.parametrize(
    "name, image",
    [
        ("black", np.zeros((1080, 64), np.uint8)),
        ("white", np.full((1080, 64), 255, np.uint8)),
        ("constant", np.full((1080, 64), 128, np.uint8)),
        ("black16", np.zeros((1080, 64), np.uint16)),
        ("white_float", np.ones((1080, 64), np.float32)),
    ],
)
def test_flat_frames_warn_and_publish_nothing(equalizer, name, image):
    dec = FrameDecoder(scene(), equalizer=equalizer)
    for i in range(3):
        pre, res = stages_finite(dec, Frame(image, i))
        assert res.packets == []
        assert res.warnings, f"{name}: an unusable frame must say so"


@pytest.mark.parametrize("equalizer", EQUALIZERS)
def test_no_source_in_view(equalizer):
    rng = np.random.default_rng(0)
    dec = FrameDecoder(scene(), equalizer=equalizer)
    for i in range(5):
        img = np.clip(rng.normal(20, 3, (1080, 64)), 0, 255).astype(np.uint8)
        _, res = stages_finite(dec, Frame(img, i))
        assert res.packets == []
        assert any("no lit source" in w for w in res.warnings)


def _decode_all(cfg: SimConfig, n: int, equalizer: str, mutate=None, binning: bool = True):
    from receiver.frontend.binning import BinningConfig
    from receiver.frontend.preprocess import PreprocessConfig

    dec = FrameDecoder(cfg.scene(), equalizer=equalizer,
                       preprocess_config=PreprocessConfig(binning=BinningConfig(enabled=binning)))
    truth, got, warnings = [], [], []
    for frame, tr in simulate_frames(cfg, n):
        if mutate is not None:
            frame.image = mutate(frame.image)
        _, res = stages_finite(dec, frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
        warnings += res.warnings
    return score_packets(truth, got), warnings


@pytest.mark.parametrize("equalizer", EQUALIZERS)
def test_single_hot_row_costs_at_most_the_packet_on_it(equalizer):
    def hot(img):
        img = img.copy()
        img[500] = 255
        return img

    cfg = SimConfig(link=LinkParams(exposure_us=exposure_for(equalizer)), snr_db=25, source_rows=(0.03, 0.97),
                    seed=2).keep_columns(64)
    score, _ = _decode_all(cfg, 30, equalizer, hot)
    assert score.false_packets == 0
    assert score.packet_errors == 0  # a packet over the hot row is dropped or right, never wrong
    assert score.decoded >= score.packets // 2


@pytest.mark.parametrize("kind", ["uint16", "float32"])
def test_16bit_and_float_frames_decode(kind):
    extra = dict(bit_depth=16) if kind == "uint16" else dict(float_frames=True)
    cfg = SimConfig(link=LinkParams(exposure_us=161.0), snr_db=25, source_rows=(0.03, 0.97), seed=4, **extra)
    cfg = cfg.keep_columns(48)
    frame0, _ = next(iter(simulate_frames(cfg, 1)))
    assert frame0.image.dtype == np.dtype(kind)
    score, _ = _decode_all(cfg, 30, "none")
    assert score.bits > 0 and score.errors == 0, score.describe()


def test_nan_and_inf_in_float_frames_are_ignored_with_a_warning():
    def poison(img):
        img = img.copy()
        img[300:303] = np.nan
        img[700, :10] = np.inf
        return img

    cfg = SimConfig(link=LinkParams(exposure_us=161.0), snr_db=25, float_frames=True,
                    source_rows=(0.03, 0.97), seed=6).keep_columns(48)
    score, warnings = _decode_all(cfg, 20, "none", poison)
    assert any("NaN or inf" in w for w in warnings)
    assert score.false_packets == 0 and score.packet_errors == 0


@pytest.mark.parametrize("equalizer", EQUALIZERS)
@pytest.mark.parametrize("snr", [0.0, -3.0])
def test_snr_at_or_below_0db_is_stable(equalizer, snr):
    """20 frames at ESR 4.7 hold 13 packets, 546 data bits.  Measured (2026-12-16, every equalizer): none
    of them is decoded at 0 or -3 dB (BER 0.5 by the missed-packet rule; the FEC limit needs about 6 dB
    and more, docs/report).  What a working decoder must do here: publish nothing wrong.  The ROI's own 16
    columns: binned 4 of the 64 into each (+6 dB) the scene is no longer this hard (the next test)."""
    cfg = SimConfig(link=LinkParams(exposure_us=444.0), snr_db=snr, source_rows=(0.03, 0.97), seed=8).keep_columns(64)
    score, _ = _decode_all(cfg, 20, equalizer, binning=False)
    assert score.packets == 13 and score.bits == 546, score.describe()  # the scene is what it claims
    assert score.false_packets == 0 and score.extra_packets == 0
    assert score.packet_errors == 0, f"a wrong packet was published: {score.describe()}"
    assert score.errors == 0.5 * 42 * score.missed  # every error is a missed packet's half of its 42 bits


@pytest.mark.parametrize("equalizer", EQUALIZERS)
def test_a_binned_roi_at_or_below_0db_is_stable(equalizer):
    """The same scene at -3 dB, binned as the default path does (4 of its 64 columns into each ROI column,
    so the ROI's own SNR is about 3 dB; measured, none of the 13 packets decodes yet): nothing wrong
    published (546 data bits)."""
    cfg = SimConfig(link=LinkParams(exposure_us=444.0), snr_db=-3.0, source_rows=(0.03, 0.97), seed=8).keep_columns(64)
    score, _ = _decode_all(cfg, 20, equalizer)
    assert score.packets == 13 and score.bits == 546, score.describe()
    assert score.false_packets == 0 and score.extra_packets == 0
    assert score.packet_errors == 0, f"a wrong packet was published: {score.describe()}"


@pytest.mark.skipif(not HAVE_CAE, reason="no shipped CAE")
@pytest.mark.parametrize("exposure", [700.0, 950.0])
def test_esr_beyond_the_shipped_models_warns_and_stays_stable(exposure):
    # the per-exposure models (here the former default, cae1d-lite-int8); the scene-general `cae` serves
    # these exposures (tests/receiver/test_general_cae.py)
    cfg = SimConfig(link=LinkParams(exposure_us=exposure), snr_db=30, source_rows=(0.03, 0.97), seed=9).keep_columns(64)
    dec = FrameDecoder(cfg.scene(), equalizer="cae1d-lite-int8")
    assert dec.model_warning and "available" in dec.model_warning
    score, _ = _decode_all(cfg, 20, "cae1d-lite-int8")
    # 13 packets, 546 data bits; measured (2026-12-16): the default CAE decodes none of them beyond its
    # models' ESR; the MLSE decodes all of them at 700 us (next test).  The CAE must warn and publish nothing wrong.
    assert score.packets == 13 and score.bits == 546, score.describe()
    assert score.false_packets == 0 and score.packet_errors == 0, score.describe()


def test_mlse_decodes_an_esr_beyond_the_shipped_models():
    """ESR 7.4 (700 us), 30 dB, 20 frames: 13 packets, 546 data bits.  Measured (2026-12-16): the MLSE
    decodes all 13 without error (at ESR 10, 950 us, it decodes none: the test above holds there)."""
    cfg = SimConfig(link=LinkParams(exposure_us=700.0), snr_db=30, source_rows=(0.03, 0.97), seed=9).keep_columns(64)
    score, _ = _decode_all(cfg, 20, "mlse")
    assert score.packets == 13 and score.bits == 546
    assert score.decoded >= 12 and score.packet_errors == 0 and score.false_packets == 0, score.describe()


@pytest.mark.skipif(not HAVE_CAE, reason="no shipped CAE")
@pytest.mark.parametrize("error", [0.10, -0.15, 0.20])
def test_declared_exposure_off_by_10_to_20_percent_is_calibrated_away(error):
    """With self-calibration the true exposure is found and packets decode as if declared right."""
    cfg = SimConfig(link=LinkParams(exposure_us=444.0), declared_exposure_us=444.0 * (1 + error), snr_db=25,
                    source_rows=(0.03, 0.97), seed=10).keep_columns(64)
    # the per-exposure cae1d-lite-int8: the scene-general `cae` is validated only up to ESR 3.3 (docs/training.md)
    dec = FrameDecoder(cfg.scene(), equalizer="cae1d-lite-int8", calibrate_every=10)
    truth, got = [], []
    for frame, tr in simulate_frames(cfg, 40):
        _, res = stages_finite(dec, frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
    score = score_packets(truth, got)
    assert abs(res.calibration["exposure_us"] / 444.0 - 1) < 0.02, res.calibration
    assert score.false_packets == 0 and score.packet_errors == 0
    assert score.decoded >= 0.9 * score.packets, score.describe()


@pytest.mark.skipif(not HAVE_CAE, reason="no shipped CAE")
@pytest.mark.parametrize("error", [0.10, 0.20])
def test_declared_exposure_off_without_calibration_stays_stable(error):
    """Without calibration a wrong model may be chosen: packets may be lost, nothing false appears on idle frames."""
    for transmit in ("data", "on"):
        cfg = SimConfig(link=LinkParams(exposure_us=444.0), declared_exposure_us=444.0 * (1 + error), snr_db=25,
                        transmit=transmit, source_rows=(0.03, 0.97), seed=10).keep_columns(64)
        score, _ = _decode_all(cfg, 30, "cae1d-lite-int8")  # what main's "cae" was when this was measured
        if transmit == "on":  # nothing sent: nothing may appear
            assert score.packets == 0 and score.false_packets == 0 and score.extra_packets == 0
        else:
            # 20 packets, 840 data bits; measured (2026-12-16): with the exposure declared 10 or 20 % long
            # and no calibration the default CAE decodes none of them (the calibrated test above decodes
            # >= 90 %).  A wrong declaration may cost packets, never a wrong one.
            assert score.packets == 20 and score.bits == 840, score.describe()
            assert score.false_packets == 0 and score.packet_errors == 0, score.describe()


@pytest.mark.parametrize("equalizer", EQUALIZERS)
def test_source_at_the_frames_edge(equalizer):
    """The source touches the top of the frame and the left edge of the sensor."""
    cfg = SimConfig(link=LinkParams(exposure_us=exposure_for(equalizer)), snr_db=25, source_rows=(0.0, 0.7),
                    source_x=0.01, source_width=60, seed=12)
    cfg = cfg.keep_columns(64) if cfg.source_center_col >= 32 else cfg.__class__(**{**cfg.__dict__, "crop_width": 64})
    score, _ = _decode_all(cfg, 20, equalizer)
    assert score.false_packets == 0 and score.packet_errors == 0
    assert score.decoded >= 0.8 * score.packets
