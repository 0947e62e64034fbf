"""--equalizer auto: the choice rule on a small synthetic table, on the shipped table's boundaries, and
through the pipeline (occ-sim scenes, bit counts stated)."""

from __future__ import annotations

import json
import logging

import pytest

from receiver.equalizers.auto import MARGIN_DB, STAY_DB, ValidationError, ValidationTable
from receiver.phy.link import LinkParams

SYM = 94.5


def link(esr: float, rpc: float = 5.0) -> LinkParams:
    return LinkParams(SYM / rpc, esr * SYM, SYM)


def synthetic() -> ValidationTable:
    """none holds from 10 dB up to ESR 2.0; cae from 15 dB at ESR 4.5-5.0 only; mlse from 8 dB everywhere."""
    esrs = [1.0 + 0.25 * k for k in range(25)]  # 1.0 .. 7.0

    def pts(rule):
        return [{"esr": e, "rows_per_chip": 5.0, "snr_hold_db": rule(e)} for e in esrs]

    data = {"format": "occ-validation/1", "card": {"how": "synthetic"}, "methods": {
        "none": {"ms_per_frame": 1.0, "points": pts(lambda e: 10.0 if e <= 2.0 else None)},
        "cae": {"ms_per_frame": 3.0, "points": pts(lambda e: 15.0 if 4.5 <= e <= 5.0 else None)},
        "mlse": {"ms_per_frame": 20.0, "points": pts(lambda e: 8.0)},
    }}
    return ValidationTable(data, "synthetic")


def test_cheapest_validated_on_both_sides_of_each_boundary():
    t = synthetic()
    need_none, need_cae, need_mlse = 10 + MARGIN_DB, 15 + MARGIN_DB, 8 + MARGIN_DB
    # the SNR boundary of none at ESR 1.5
    assert t.choose(link(1.5), need_none + 0.05).name == "none"
    c = t.choose(link(1.5), need_none - 0.05)
    assert c.name == "mlse" and c.validated and "none" in c.reason and "needs 11" in c.reason
    # the ESR boundary of none: 2.0 holds, 2.25 does not, so 2.1 (bracketed by both) is not validated
    assert t.choose(link(2.0), 25).name == "none"
    assert t.choose(link(2.1), 25).name == "mlse"
    # cae: ESR 4.5-5.0 from 16 dB
    assert t.choose(link(4.7), need_cae + 0.05).name == "cae"
    assert t.choose(link(4.7), need_cae - 0.05).name == "mlse"
    assert t.choose(link(4.4), 30).name == "mlse" and t.choose(link(5.1), 30).name == "mlse"
    # mlse's own SNR boundary: below it nothing is validated, mlse is used and says so
    assert t.choose(link(4.0), need_mlse + 0.05).validated
    c = t.choose(link(4.0), need_mlse - 0.05)
    assert c.name == "mlse" and not c.validated and "outside every validated range" in c.reason
    # outside the measured ESR or rows per chip: never validated
    assert not t.choose(link(7.5), 30).validated
    c = t.choose(link(1.5, rpc=6.0), 30)
    assert not c.validated and "rows per chip" in c.reason


def test_the_threshold_comes_first_where_it_holds_whatever_its_timing():
    # a network timed as cheap as the threshold (or cheaper, within the timing's noise) is not chosen
    # where the threshold holds; elsewhere the costs order the networks as before
    esrs = [1.0 + 0.25 * k for k in range(25)]

    def pts(rule):
        return [{"esr": e, "rows_per_chip": 5.0, "snr_hold_db": rule(e)} for e in esrs]

    data = {"format": "occ-validation/1", "card": {"how": "synthetic"}, "methods": {
        "none": {"ms_per_frame": 1.82, "points": pts(lambda e: 10.0 if e <= 2.0 else None)},
        "cae1d-lite-int8": {"ms_per_frame": 1.81, "points": pts(lambda e: 12.0)},
        "cae": {"ms_per_frame": 2.5, "points": pts(lambda e: 9.0)},
        "mlse": {"ms_per_frame": 8.0, "points": pts(lambda e: 8.0)},
    }}
    t = ValidationTable(data, "synthetic")
    assert t.methods == ["none", "cae1d-lite-int8", "cae", "mlse"]
    assert t.choose(link(1.5), 20).name == "none"
    assert t.choose(link(3.0), 20).name == "cae1d-lite-int8"  # none does not hold there
    assert t.choose(link(3.0), 12.5).name == "cae"  # nor lite at 12.5 dB (needs 13)


def test_a_second_look_goes_just_before_its_first_equalizer_whatever_their_timings():
    """cae+mlse runs cae on every frame and mlse only over a lost or doubted packet's rows: ranked at cae's
    cost, just before it, so that where both hold the safer one runs; where only cae holds, cae does."""
    esrs = [1.0 + 0.25 * k for k in range(25)]

    def pts(rule):
        return [{"esr": e, "rows_per_chip": 5.0, "snr_hold_db": rule(e)} for e in esrs]

    for timed in (0.80, 0.90):  # the second look timed a little cheaper, or dearer, than cae alone
        data = {"format": "occ-validation/1", "card": {"how": "synthetic"}, "methods": {
            "none": {"ms_per_frame": 0.6, "points": pts(lambda e: 10.0 if e <= 2.0 else None)},
            "cae1d-lite-int8": {"ms_per_frame": 0.55, "points": pts(lambda e: None)},
            "cae": {"ms_per_frame": 0.85, "points": pts(lambda e: 9.0)},
            "cae+mlse": {"ms_per_frame": timed, "points": pts(lambda e: 7.0 if e <= 5.0 else None)},
            "mlse": {"ms_per_frame": 4.1, "points": pts(lambda e: 6.0)},
        }}
        t = ValidationTable(data, "synthetic")
        assert t.methods == ["none", "cae1d-lite-int8", "cae+mlse", "cae", "mlse"]
        assert t.choose(link(3.0), 20).name == "cae+mlse"
        assert t.choose(link(6.0), 20).name == "cae"  # the second look is not validated there
        assert t.choose(link(3.0), 9.5).name == "cae+mlse"  # cae needs 10 dB
        assert t.choose(link(6.0), 9.5).name == "mlse"


def test_hysteresis_keeps_the_current_choice_just_below_the_margin():
    t = synthetic()
    snr = 15 + MARGIN_DB - STAY_DB / 2
    assert t.choose(link(4.7), snr).name == "mlse"  # would not switch to cae here
    assert t.choose(link(4.7), snr, current="cae").name == "cae"  # but keeps it
    assert t.choose(link(4.7), 15 + MARGIN_DB - STAY_DB - 0.05, current="cae").name == "mlse"


def test_auto_is_never_its_own_candidate():
    t = synthetic()
    data = {"format": "occ-validation/1", "methods": {
        "auto": {"ms_per_frame": 0.1, "points": [{"esr": 1.5, "rows_per_chip": 5.0, "snr_hold_db": 0.0}]},
        "mlse": {"ms_per_frame": 20.0, "points": [{"esr": 1.5, "rows_per_chip": 5.0, "snr_hold_db": 0.0}]}}}
    t = ValidationTable(data)
    assert t.methods == ["mlse"] and t.choose(link(1.5), 20).name == "mlse"


def test_unknown_snr_is_never_validated():
    c = synthetic().choose(link(1.5), None)
    assert c.name == "mlse" and not c.validated and "SNR not measured" in c.reason


@pytest.mark.parametrize("text, message", [
    ("{", "cannot read the validation table"),
    ('{"format": "other"}', "not an occ-validation/1 table"),
    ('{"format": "occ-validation/1", "methods": {"none": {"points": [{"esr": 1}]}}}', "malformed validation table"),
])
def test_bad_tables_are_one_line_errors(tmp_path, text, message):
    p = tmp_path / "validation.json"
    p.write_text(text)
    with pytest.raises(ValidationError) as e:
        ValidationTable.load(p)
    assert message in str(e.value) and str(p) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValidationError, match="not found"):
        ValidationTable.load(tmp_path / "none.json")


# -- the shipped table ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shipped():
    return ValidationTable.shipped()


def test_shipped_table_has_its_card_and_every_method(shipped):
    for m in ("none", "cae", "mlse"):
        assert m in shipped.points and len(shipped.points[m]) >= 29, m
    card = shipped.card
    assert card["min_bits_per_cell"] >= 1600 and "machine" in card and "occ-rx validate" in card["command"]
    assert shipped.methods[0] == "none" and shipped.methods[-1] == "mlse"  # cheapest first, by ms per frame


def _boundaries(table: ValidationTable, method: str):
    """Neighbouring measured points (same rows per chip) where ``method`` holds at one and not the other."""
    pts = sorted(table.points[method], key=lambda p: (p.rpc, p.esr))
    for a, b in zip(pts, pts[1:]):
        if a.rpc == b.rpc and (a.hold is None) != (b.hold is None):
            yield (a, b) if a.hold is not None else (b, a)


@pytest.mark.parametrize("method", ["none", "cae"])
def test_shipped_choice_on_both_sides_of_a_measured_boundary(shipped, method):
    pairs = list(_boundaries(shipped, method))
    assert pairs, f"no boundary of {method} in the shipped table"
    for good, bad in pairs:
        snr = max(good.hold, 0.0) + MARGIN_DB + 0.5
        on = shipped.choose(LinkParams(SYM / good.rpc, good.esr * SYM, SYM), snr)
        off = shipped.choose(LinkParams(SYM / bad.rpc, bad.esr * SYM, SYM), snr)
        # where the method holds, auto takes it or something cheaper that also holds there
        assert shipped.cost[on.name] <= shipped.cost[method], (good, on)
        assert off.name != method, (bad, off)


# -- through the pipeline -----------------------------------------------------------------------------
def _table_file(tmp_path) -> str:
    """none holds up to ESR 1.8 from 10 dB, cae nowhere, mlse from 5 dB: ESR 1.0-7.0 at 5 rows per chip."""
    esrs = [1.0 + 0.2 * k for k in range(31)]
    data = {"format": "occ-validation/1", "card": {"how": "test table"}, "methods": {
        "none": {"ms_per_frame": 1.0, "points": [{"esr": e, "rows_per_chip": 5.0,
                                                   "snr_hold_db": 10.0 if e <= 1.8 else None} for e in esrs]},
        "cae": {"ms_per_frame": 3.0, "points": [{"esr": e, "rows_per_chip": 5.0, "snr_hold_db": None}
                                                 for e in esrs]},
        "mlse": {"ms_per_frame": 20.0, "points": [{"esr": e, "rows_per_chip": 5.0, "snr_hold_db": 5.0}
                                                   for e in esrs]},
    }}
    p = tmp_path / "validation.json"
    p.write_text(json.dumps(data))
    return str(p)


def _scene(exposure_us, snr_db, seed=2):
    from receiver.phy.framing import Framing
    from receiver.tools.simulate import SimConfig

    return SimConfig(link=LinkParams(18.9, exposure_us, SYM), framing=Framing(data_bits=18), snr_db=snr_db,
                     source_rows=(0.05, 0.95), seed=seed).keep_columns(32)


def _decode(dec, cfg, n):
    from receiver.tools.scoring import score_packets
    from receiver.tools.simulate import simulate_frames

    truth, got, used = [], [], []
    for frame, tr in simulate_frames(cfg, n):
        res = dec.decode(frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
        used.append(res.equalizer)
    return score_packets(truth, got), used


def test_auto_in_the_pipeline_follows_the_scene_and_logs_why(tmp_path, caplog):
    from receiver.pipeline import FrameDecoder

    table = _table_file(tmp_path)
    caplog.set_level(logging.INFO, logger="occ-rx")
    # ESR 1.27 at 25 dB: the threshold is enough (18-bit packets, 12 frames)
    cfg = _scene(120.0, 25.0)
    dec = FrameDecoder(cfg.scene(), equalizer="auto", validation=table)
    score, used = _decode(dec, cfg, 12)
    assert set(used) == {"none"} and score.bits >= 400 and score.errors == 0 and score.false_packets == 0
    assert any("auto:" in r.message and "none holds from 10 dB" in r.message for r in caplog.records)
    # the same link, the SNR falls to 6 dB: the smoothed SNR crosses 11 dB and auto moves to mlse, saying so
    caplog.clear()
    score, used = _decode(dec, _scene(120.0, 6.0, seed=3), 20)
    assert used[0] == "none" and used[-1] == "mlse"
    assert any("auto: none -> " in r.message and "mlse" in r.message for r in caplog.records)
    # ESR 4.0 at 20 dB: only mlse is validated (no wrong packet either way)
    caplog.clear()
    cfg = _scene(380.0, 20.0)
    score, used = _decode(FrameDecoder(cfg.scene(), equalizer="auto", validation=table), cfg, 12)
    assert set(used) == {"mlse"} and score.bits >= 400 and score.errors == 0 and score.false_packets == 0, score.describe()


def test_a_named_equalizer_outside_its_validated_range_warns(tmp_path, caplog):
    from receiver.pipeline import FrameDecoder

    caplog.set_level(logging.INFO, logger="occ-rx")
    cfg = _scene(380.0, 20.0)
    dec = FrameDecoder(cfg.scene(), equalizer="none", validation=_table_file(tmp_path))
    _decode(dec, cfg, 3)
    warn = [r.message for r in caplog.records if r.levelno == logging.WARNING and "outside its validated range" in r.message]
    assert len(warn) == 1 and "equalizer none at ESR 4.02" in warn[0]  # once, not every frame


def test_auto_without_a_table_is_a_clear_error(tmp_path):
    from receiver.pipeline import FrameDecoder

    with pytest.raises(ValidationError, match="validation table not found"):
        FrameDecoder(_scene(120.0, 20.0).scene(), equalizer="auto", validation=tmp_path / "missing.json")


def test_auto_on_a_demosaiced_scene_chooses_by_the_noise_the_equalizers_see():
    """660 us on the IMX219 row period at 14 dB, every frame blurred [1, 2, 1] / 4 across the columns
    as a demosaic does.  The blur hides noise from neighbour differences: the estimate before
    receiver/frontend/snr.py read these frames at 22.1 dB, so auto chose the CAE (then validated there
    from 21 dB only) and lost 42 of 1,620 bits (4 packets).  Now it reads about 13 dB, runs what the
    shipped table validates at that reading (mlse with the tables before session 18, cae+mlse since),
    which holds at the true 14 dB too, and the scene holds (>= 1,600 data bits, BER <= 1e-3, no wrong
    packet)."""
    from dataclasses import replace

    import cv2
    import numpy as np

    from receiver.pipeline import FrameDecoder
    from receiver.tools import grid
    from receiver.tools.scoring import score_packets

    from receiver.frontend.binning import BinningConfig
    from receiver.frontend.preprocess import PreprocessConfig

    frames, cfg = grid.FrameStore(grid.Point(660.0, 18.903508771929825, "imx219-1080p"), 1600).get(14.0)
    blur = np.array([[0.25, 0.5, 0.25]], np.float32)
    # the ROI's own 16 columns: at 14 dB the column binning would lift its SNR (tests/receiver/test_binning.py)
    dec = FrameDecoder(cfg.scene(), equalizer="auto", preprocess_config=PreprocessConfig(binning=BinningConfig(enabled=False)))
    truth, got, used, snr = [], [], set(), None
    for frame, tr in frames:
        res = dec.decode(replace(frame, image=cv2.filter2D(frame.image, -1, blur, borderType=cv2.BORDER_REFLECT)))
        truth += tr
        got += [p.to_dict() for p in res.packets]
        used.add(res.equalizer)
        snr = res.snr_db
    score = score_packets(truth, got)
    from receiver.equalizers.auto import ValidationTable

    table = ValidationTable.shipped()
    chosen = table.choose(cfg.link, snr).name
    assert snr is not None and snr < 15.0 and used == {chosen}, (used, snr, chosen)
    at_true = table.covers(chosen, cfg.link, 14.0, margin=0.0)
    assert at_true[0], at_true
    assert score.bits >= 1600 and score.ber <= 1e-3 and score.false_packets == 0, score.describe()


def test_the_snr_is_read_every_fourth_frame_and_follows_a_step_as_before(tmp_path, monkeypatch):
    """auto reads the SNR from every SNR_EVERY-th frame (until a first reading, from every frame); each reading
    k frames after the last weighs 1 - 0.8**k, so after a 25 -> 6 dB step the smoothed value is as close to
    6 dB after 16 frames as a reading of every frame would have been (within 1 dB); between readings it holds."""
    from receiver.frontend import snr as snr_mod
    from receiver.pipeline import FrameDecoder, _AutoState
    from receiver.tools.simulate import simulate_frames

    calls = []
    real = snr_mod.estimate_snr_db
    monkeypatch.setattr(snr_mod, "estimate_snr_db", lambda roi: calls.append(1) or real(roi))
    table = _table_file(tmp_path)
    high, low = _scene(120.0, 25.0), _scene(120.0, 6.0, seed=3)

    def run(every):
        monkeypatch.setattr(_AutoState, "SNR_EVERY", every)
        dec = FrameDecoder(high.scene(), equalizer="auto", validation=table)
        calls.clear()
        trace = [dec.decode(f).snr_db for f, _ in simulate_frames(high, 8)]
        n_high = len(calls)
        trace += [dec.decode(f).snr_db for f, _ in simulate_frames(low, 16)]
        return trace, n_high, len(calls)

    every4, read4, total4 = run(4)
    every1, read1, total1 = run(1)
    assert (read1, total1) == (8, 24) and (read4, total4) == (2, 6)  # frames 1, 5 | 9, 13, 17, 21
    assert every4[9] == every4[10] == every4[11] == every4[8] != every4[7]  # read at frame 9, held to 12
    assert every4[-1] < 8.0 and abs(every4[-1] - every1[-1]) < 1.0, (every4[-8:], every1[-8:])
