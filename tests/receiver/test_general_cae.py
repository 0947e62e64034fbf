"""The scene-general CAE as the receiver runs it (``--equalizer cae``): the shipped model, its ranges,
the warning outside the validated range, the refusal of scenes it cannot serve, and BER on
occ-sim scenes it never saw (an untrained exposure at a row period other than the IMX219's).

Real parts only: the shipped ONNX model through onnxruntime, occ-sim frames, the CLI.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

from receiver.equalizers import models
from receiver.equalizers.general import GeneralCaeEqualizer
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.service.cli import main
from receiver.tools.scoring import score_packets
from receiver.tools.simulate import SimConfig, simulate_frames, write_capture
from receiver.types import RoiSignal, SceneInfo

MIN_BITS = 1_600


def _general():
    found = [m for m in models.available_models() if m.topology == "cae-general"]
    if not found:
        pytest.fail("the shipped scene-general model models/cae-general.onnx is missing")
    return found[0]


def test_the_shipped_model_takes_two_planes_and_says_its_ranges():
    info = _general()
    assert info.input_shape == ("N", 2, 256, 16)
    g = info.general
    assert g["canonical_rows_per_chip"] == 5.0
    e_lo, e_hi = g["trained"]["esr"]
    assert e_lo <= 0.53 and e_hi >= 10.5  # 50-1000 us at the 94.5 us chip
    n_lo, n_hi = g["trained"]["rows_per_chip"]
    assert n_lo <= 3.26 and n_hi >= 7.07  # row periods 13.36-29 us
    # the validated range (measured, docs/training.md) lies inside what the receiver would run at all
    v_esr, v_npps = g["validated"]["esr"], g["validated"]["rows_per_chip"]
    assert models.SERVABLE_ESR[0] <= v_esr[0] < v_esr[1] <= models.SERVABLE_ESR[1] * e_hi
    assert models.SERVABLE_ROWS_PER_CHIP[0] <= v_npps[0] < v_npps[1] <= models.SERVABLE_ROWS_PER_CHIP[1] * n_hi
    m = models.load_onnx(info.path)
    z = np.random.default_rng(0).standard_normal((3, 2, 256, 16)).astype(np.float32)
    z[:, 1] = np.log10(4.7)
    y = m.run(z)
    assert y.shape == (3, 1, 256, 1) and np.isfinite(y).all() and (y >= 0).all() and (y <= 1).all()
    with pytest.raises(ValueError, match=r"input must be \(N, 2, 256, 16\)"):
        m.run(z[:, :1])


def test_conditioning_plane_changes_the_output():
    # the network reads the ESR: the same window with ESR 1 and ESR 8 declared gives different chip levels
    m = models.load_onnx(_general().path)
    z = np.random.default_rng(1).standard_normal((1, 2, 256, 16)).astype(np.float32)
    a, b = z.copy(), z.copy()
    a[:, 1], b[:, 1] = 0.0, np.log10(8.0)
    assert np.abs(m.run(a) - m.run(b)).mean() > 0.01


def test_equalized_keeps_one_level_per_roi_row_at_every_row_period():
    m = models.load_onnx(_general().path)
    eq = GeneralCaeEqualizer(m)
    rng = np.random.default_rng(2)
    for ts in (13.36, 18.904, 29.0):
        link = LinkParams(row_period_us=ts, exposure_us=312.0)
        roi = RoiSignal(pixels=rng.random((900, 16)).astype(np.float32), row0=40, link=link)
        out = eq.equalize(roi)
        assert out.values.shape == (900,) and out.valid.shape == (900,)
        assert np.isfinite(out.values).all()
        assert eq.resampler(900, link.rows_per_chip).length == pytest.approx(899 * 5 / link.rows_per_chip + 1, abs=1)


def test_a_scene_outside_the_validated_range_is_logged(caplog):
    info = _general()
    v_hi = info.general["validated"]["esr"][1]
    t_hi = info.general["trained"]["esr"][1]
    esr = min(v_hi * 1.1, t_hi * 1.15)
    if esr <= v_hi:
        pytest.skip("validated up to the servable limit")
    link = LinkParams(exposure_us=esr * 94.5)
    with caplog.at_level(logging.WARNING, logger="occ-rx.pipeline"):
        dec = FrameDecoder(SceneInfo(link=link), equalizer="cae")
    assert dec.model_warning and "outside its validated range" in dec.model_warning
    assert any("outside its validated range" in r.getMessage() for r in caplog.records)


def test_in_range_scene_has_no_warning():
    v = _general().general["validated"]
    esr = float(np.sqrt(v["esr"][0] * v["esr"][1]))
    npps = 0.5 * (v["rows_per_chip"][0] + v["rows_per_chip"][1])
    link = LinkParams(row_period_us=94.5 / npps, exposure_us=esr * 94.5)
    _, warning = models.choose_model(link, topology="cae-general")
    assert warning is None


@pytest.mark.parametrize("link, what", [
    (LinkParams(exposure_us=1400.0), "ESR 14.81"),
    (LinkParams(row_period_us=50.0, exposure_us=300.0), "1.89 rows per chip"),
])
def test_scenes_it_cannot_serve_are_refused_in_one_line(link, what):
    with pytest.raises(models.ModelError) as e:
        FrameDecoder(SceneInfo(link=link, height=600), equalizer="cae")
    msg = str(e.value)
    assert "cannot serve this scene" in msg and what in msg and "\n" not in msg


def test_cli_refuses_an_unservable_capture_with_one_line(tmp_path, capsys):
    cfg = SimConfig(link=LinkParams(exposure_us=1400.0), snr_db=20.0, height=200, width=320, source_x=0.5,
                    source_width=40, seed=1)
    write_capture(cfg, 2, tmp_path / "cap")
    code = main(["--replay", str(tmp_path / "cap"), "--equalizer", "cae", "--log-level", "warning"])
    err = capsys.readouterr().err
    assert code != 0
    lines = [x for x in err.splitlines() if "cannot serve" in x]
    assert len(lines) == 1 and "Traceback" not in err, err


def _ber(ts: float, exposure_us: float, snr_db: float, seed: int, equalizer: str = "cae"):
    cfg = SimConfig(link=LinkParams(row_period_us=ts, exposure_us=exposure_us), snr_db=snr_db,
                    source_rows=(0.03, 0.97), seed=seed).keep_columns(64)
    dec = FrameDecoder(cfg.scene(), equalizer=equalizer)
    truth, got, bits = [], [], 0
    for frame, tr in simulate_frames(cfg, 200):
        truth += tr
        bits += sum(len(t["data_bits"]) for t in tr)
        got += [p.to_dict() for p in dec.decode(frame).packets]
        if bits >= MIN_BITS:
            break
    return score_packets(truth, got)


@pytest.mark.parametrize("ts, exposure_us", [(15.17, 280.0), (29.0, 200.0)])
def test_ber_at_an_untrained_exposure_and_a_non_imx219_row_period(ts, exposure_us):
    # neither exposure nor row period is a training point (training draws continuous ranges), and occ-sim
    # frames (sRGB 8-bit, shot noise, fall-off, background) are not the training generator's windows
    s = _ber(ts, exposure_us, 20.0, seed=31)
    print(f"Ts {ts} us, {exposure_us} us, 20 dB: {s.describe()}, {s.missed} of {s.packets} missed")
    assert s.bits >= MIN_BITS, f"only {s.bits} data bits"
    assert s.ber <= 1e-3, s.describe()
    assert s.false_packets == 0
