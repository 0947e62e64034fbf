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


def _family() -> list[models.ModelInfo]:
    found = [m for m in models.available_models() if m.topology == "cae-general"]
    if not found:
        pytest.fail("the shipped scene-general models (models/cae-general*.onnx) are missing")
    return found


def _member_for(esr: float) -> models.ModelInfo:
    return models.choose_general(_family(), LinkParams(exposure_us=esr * 94.5))


def test_the_shipped_family_takes_two_planes_and_says_its_ranges():
    fam = _family()
    assert 1 <= len(fam) <= 4  # "one network, or a very small family"
    for info in fam:
        assert info.input_shape == ("N", 2, 256, 16)
        g = info.general
        assert g["canonical_rows_per_chip"] == 5.0
        e_lo, e_hi = g["trained"]["esr"]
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
    # together the members were trained over 50-1000 us at the 94.5 us chip
    assert min(m.general["trained"]["esr"][0] for m in fam) <= 0.53
    assert max(m.general["trained"]["esr"][1] for m in fam) * models.SERVABLE_ESR[1] >= 10.5


def test_conditioning_plane_changes_the_output():
    # the network reads the ESR: the same window with two ESRs of its band declared gives different chip levels
    for info in _family():
        lo, hi = info.general["trained"]["esr"]
        m = models.load_onnx(info.path)
        z = np.random.default_rng(1).standard_normal((1, 2, 256, 16)).astype(np.float32)
        a, b = z.copy(), z.copy()
        a[:, 1], b[:, 1] = np.log10(lo), np.log10(hi)
        assert np.abs(m.run(a) - m.run(b)).mean() > 0.01, info.path.name


def test_equalized_keeps_one_level_per_roi_row_at_every_row_period():
    m = models.load_onnx(_member_for(312.0 / 94.5).path)
    eq = GeneralCaeEqualizer(m)
    rng = np.random.default_rng(2)
    for ts in (13.36, 18.904, 29.0):
        link = LinkParams(row_period_us=ts, exposure_us=312.0)
        roi = RoiSignal(pixels=rng.random((900, 16)).astype(np.float32), row0=40, link=link)
        out = eq.equalize(roi)
        assert out.values.shape == (900,) and out.valid.shape == (900,)
        assert np.isfinite(out.values).all()
        assert eq.resampler(900, link.rows_per_chip).length == pytest.approx(899 * 5 / link.rows_per_chip + 1, abs=1)


@pytest.mark.parametrize("ts,exposure_us", [(18.904, 435.0), (13.36, 300.0), (29.0, 250.0), (15.17, 620.0)])
def test_the_composed_windows_equal_resampling_splitting_and_merging_step_by_step(ts, exposure_us):
    """The equalizer reads its windows straight from the ROI rows and maps the outputs straight back
    (receiver.equalizers.general.FusedPlan): the same chip levels as resampling, splitting, the cross-fade
    and resampling back one after another, to float32 rounding (the windows differ in their last bits, which
    the network carries to at most 1.3e-6 on emulated aarch64; 5e-6 here), at four row periods (3.3-7.1 rows a
    chip)."""
    cfg = SimConfig(link=LinkParams(row_period_us=ts, exposure_us=exposure_us), snr_db=15.0, seed=2).keep_columns(64)
    fd = FrameDecoder(cfg.scene(), equalizer="cae")
    for frame, _ in simulate_frames(cfg, 2):
        roi = fd.preprocessor.process(frame).roi
        eq, _ = fd.equalizer_for(cfg.link)
        fused = eq.equalize(roi)
        rs = eq.resampler(roi.rows, roi.link.rows_per_chip)
        assert eq.fused_plan(rs) is not None
        eq._fused = (rs, None)  # no plan: the step-by-step path
        plain = eq.equalize(roi)
        eq._fused = None
        assert fused.values.dtype == plain.values.dtype == np.float32
        assert np.array_equal(fused.valid, plain.valid)
        np.testing.assert_allclose(fused.values, plain.values, rtol=0, atol=5e-6)
    # an ROI shorter than one window has no plan and takes the padded step-by-step path
    short = eq.resampler(120, cfg.link.rows_per_chip)
    assert eq.fused_plan(short) is None


def test_a_scene_outside_the_validated_range_is_logged(caplog):
    fam = _family()
    v_hi = max(m.general["validated"]["esr"][1] for m in fam)
    t_hi = max(m.general["trained"]["esr"][1] for m in fam)
    esr = min(v_hi * 1.1, t_hi * 1.15)
    if esr <= v_hi:
        pytest.skip("validated up to the servable limit")
    link = LinkParams(exposure_us=esr * 94.5)
    with caplog.at_level(logging.WARNING, logger="occ-rx.pipeline"):
        dec = FrameDecoder(SceneInfo(link=link), equalizer="cae")
    assert dec.model_warning and "outside its validated range" in dec.model_warning
    assert any("outside its validated range" in r.getMessage() for r in caplog.records)


def test_the_table_points_at_a_validated_range_edge_are_inside_it():
    """The cards' validated ranges are written to two decimals from the table's points; a camera of the table
    at the edge (IMX477 1332x990 at 11.9118 rows a chip, IMX219 1080p at 4.9989) is inside, not warned of."""
    from receiver.phy.sensors import SENSORS
    edges = 0
    for info in _family():
        v = info.general["validated"]
        esr = float(np.sqrt(v["esr"][0] * v["esr"][1]))
        for cam in SENSORS.values():
            link = LinkParams(row_period_us=cam.row_period_us, exposure_us=esr * 94.5)
            npps = link.rows_per_chip
            inside = v["rows_per_chip"][0] <= round(npps, 2) <= v["rows_per_chip"][1]
            edges += inside and not v["rows_per_chip"][0] <= npps <= v["rows_per_chip"][1]
            warning = models.check_general_scene(info, link)
            assert (warning is None) == inside, (info.path.name, cam, npps, warning)
    assert edges >= 1  # the family has a range whose edge is a table camera's rows per chip


def test_in_range_scenes_have_no_warning_and_get_their_own_member():
    for info in _family():
        v = info.general["validated"]
        esr = float(np.sqrt(v["esr"][0] * v["esr"][1]))
        npps = 0.5 * (v["rows_per_chip"][0] + v["rows_per_chip"][1])
        link = LinkParams(row_period_us=94.5 / npps, exposure_us=esr * 94.5)
        chosen, warning = models.choose_model(link, topology="cae-general")
        assert warning is None and chosen.path == info.path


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


def _member(name: str, validated: tuple[float, float], trained: tuple[float, float]) -> models.ModelInfo:
    from pathlib import Path

    g = {"canonical_rows_per_chip": 5.0, "conditioning": "log10_esr",
         "trained": {"esr": list(trained), "rows_per_chip": [2.5, 9.0]},
         "validated": {"esr": list(validated), "rows_per_chip": [3.25, 7.08]}}
    return models.ModelInfo(path=Path(name), exposure_us=444.0, row_period_us=18.9, symbol_us=94.5,
                            topology="cae-general", esr=4.7, train_snr_db=None, val_loss=None, params=None,
                            version="test", general=g)


@pytest.mark.parametrize("exposure_us, row_period_us, expected", [
    (150.0, 18.9, "low.onnx"),      # ESR 1.6: only the low band validates it
    (400.0, 18.9, "mid.onnx"),      # ESR 4.2
    (600.0, 18.9, "high.onnx"),     # ESR 6.3
    (340.0, 18.9, "mid.onnx"),      # ESR 3.6: low and mid both trained there; mid's band is centred nearer
    (20.0, 18.9, "low.onnx"),       # ESR 0.21: below every band, the low band's trained range is nearest
    (950.0, 18.9, "high.onnx"),     # ESR 10: low and high trained there; high's band is centred nearer
    (600.0, 8.0, "high.onnx"),      # 11.8 rows per chip: rows per chip do not choose (every band has them)
    (280.0, 18.9, "mid.onnx"),      # ESR 2.96: the choice follows the trained bands, not the validated ones
])
def test_the_family_member_is_the_one_whose_band_holds_the_scene(exposure_us, row_period_us, expected):
    family = [_member("low.onnx", (0.9, 3.3), (0.3, 11.0)), _member("mid.onnx", (3.3, 5.0), (2.8, 5.6)),
              _member("high.onnx", (5.0, 8.5), (4.6, 11.0))]
    link = LinkParams(row_period_us=row_period_us, exposure_us=exposure_us)
    for order in (family, family[::-1]):
        assert models.choose_general(order, link).path.name == expected


def test_a_cae_on_a_manchester_null_says_so_and_names_the_way_out(caplog):
    link = LinkParams(exposure_us=567.0)  # ESR 6.0: three whole bits
    with caplog.at_level(logging.WARNING, logger="occ-rx.pipeline"):
        dec = FrameDecoder(SceneInfo(link=link), equalizer="cae")
    w = dec.model_warning or ""
    assert "3 whole Manchester bits" in w and "mlse" in w, w
    assert " 476 or 658 us" in w  # 16 % either side of the null
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="occ-rx.pipeline"):
        dec = FrameDecoder(SceneInfo(link=LinkParams(exposure_us=640.0)), equalizer="cae")
    assert "Manchester" not in (dec.model_warning or "")


def test_non_finite_model_output_never_reaches_a_decision():
    """If the network returns NaN or inf for some window rows (a broken model file, say), the fused path
    marks the ROI rows that read them invalid, sets them to 0.5 and says so; the rest is unchanged."""
    m = models.load_onnx(_member_for(312.0 / 94.5).path)

    class Poisoned:  # the shipped model, with NaN and inf written into one window's output
        info = m.info

        def run_at_esr(self, z, log10_esr):
            y = m.run_at_esr(z, log10_esr).copy()
            y[1, 0, 100:110, 0] = np.nan
            y[1, 0, 110, 0] = np.inf
            return y

    link = LinkParams(exposure_us=312.0)
    roi = RoiSignal(pixels=np.random.default_rng(3).random((900, 16)).astype(np.float32), row0=0, link=link)
    clean = GeneralCaeEqualizer(m).equalize(roi)
    out = GeneralCaeEqualizer(Poisoned()).equalize(roi)
    assert np.isfinite(out.values).all() and out.values.dtype == np.float32
    bad = ~out.valid
    assert 0 < bad.sum() <= 20 and (out.values[bad] == 0.5).all()
    assert np.array_equal(out.values[~bad], clean.values[~bad])
    assert any("non-finite values; those rows are ignored" in w for w in out.warnings)


@pytest.mark.parametrize("exposure_us, stem", [
    (50.0, "cae-general-low"), (210.0, "cae-general-low"), (260.0, "cae-general-low"),  # ESR 0.53-2.75
    (285.0, "cae-general-mid"), (460.0, "cae-general-mid"),  # ESR 3.02-4.87
    (485.0, "cae-general-high"), (785.0, "cae-general-high"), (1000.0, "cae-general-high"),  # ESR 5.13-10.6
])
def test_the_shipped_family_serves_each_band_with_its_member(exposure_us, stem):
    """The shipped members and their trained bands: -low (ESR 0.4-3.4, the searched layout since session
    11) below ESR 2.8, where -mid's band starts; -high from 5.11 up, to the 1,000 us the issue asks for."""
    info, _ = models.choose_model(LinkParams(exposure_us=exposure_us), topology="cae-general")
    assert info.path.stem == stem


# -- cae-fast: the convolution-only members, a family of its own -----------------------------------------------
@pytest.mark.parametrize("exposure_us, stem", [
    (210.0, "cae-fast-low"), (435.0, "cae-fast-mid"), (660.0, "cae-fast-high"), (1000.0, "cae-fast-high"),
])
def test_cae_fast_is_a_family_of_its_own_with_a_member_for_each_band(exposure_us, stem):
    """``--equalizer cae-fast`` picks among the convolution-only members only, and ``cae`` never picks one of
    them: the two families share inputs, bands and the equalizer code, not their models."""
    link = LinkParams(exposure_us=exposure_us)
    info, _ = models.choose_model(link, topology="cae-general-fast")
    assert info.path.stem == stem
    assert models.choose_model(link, topology="cae-general")[0].path.stem == stem.replace("cae-fast", "cae-general")
    dec = FrameDecoder(SceneInfo(link=link), equalizer="cae-fast")
    eq, path = dec.equalizer_for(link)
    assert isinstance(eq, GeneralCaeEqualizer) and path is not None and path.stem == stem


def test_cae_fast_members_have_no_recurrent_layer():
    """What makes them cheaper (docs/auto.md, Session 19): the GRU runs its rows one after another, so it costs
    more time than its MACs say (a recurrent member's card counts 2.15 M MACs a window against the fast ones'
    2.21 M, and it runs slower); the speed itself is measured by ``occ-rx bench``, never asserted here."""
    import onnx

    for e in (210.0, 435.0, 660.0):
        fast, full = (models.choose_model(LinkParams(exposure_us=e), topology=t)[0].path
                      for t in ("cae-general-fast", "cae-general"))
        ops_fast = {n.op_type for n in onnx.load(str(fast)).graph.node}
        ops_full = {n.op_type for n in onnx.load(str(full)).graph.node}
        assert "GRU" not in ops_fast and "GRU" in ops_full, (e, sorted(ops_fast))


def test_cae_fast_decodes_an_untrained_exposure_at_a_non_imx219_row_period():
    s = _ber(15.17, 230.0, 20.0, seed=33, equalizer="cae-fast")  # IMX477 2028x1080; 230 us is no training point
    print(f"cae-fast, Ts 15.17 us, 230 us, 20 dB: {s.describe()}, {s.missed} of {s.packets} missed")
    assert s.bits >= MIN_BITS, f"only {s.bits} data bits"
    assert s.ber <= 1e-3 and s.false_packets == 0, s.describe()
