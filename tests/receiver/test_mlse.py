"""MLSE detector: exactness on noiseless signals, Viterbi = brute-force ML, the Equalizer contract."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from receiver.phy import exposure as expo
from receiver.equalizers import make_equalizer
from receiver.equalizers.base import Equalizer
from receiver.types import RoiSignal
from receiver.equalizers.mlse import (
    Channel,
    MlseEqualizer,
    branch_metrics,
    build_trellis,
    max_log_bcjr,
    viterbi,
    viterbi_metrics,
)
from receiver.phy.link import LinkParams

TS, TSYM = 18.904, 94.5
P = TSYM / TS


def synth(esr, n_bits, rng, snr_db=None, cols=16, gain=None, offset=None):
    """A RoiSignal made directly with the exposure model: random bits, sub-row phase, gain, offset."""
    e = esr * P
    bits = rng.integers(0, 2, n_bits)
    chips = np.stack([1 - bits, bits], -1).ravel().astype(float)
    c0 = -rng.uniform(0, 2 * P)
    n_rows = int(n_bits * 2 * P + c0 - e) - 1
    r = expo.integrate_rows(chips, c0, P, np.arange(n_rows, dtype=float), e)
    g = rng.uniform(0.3, 1.0) if gain is None else gain
    o = rng.uniform(0.0, 0.2) if offset is None else offset
    s = g * r + o
    col_gain = rng.uniform(0.8, 1.2, cols)  # columns see the source a little differently
    px = s[:, None] * col_gain[None, :]
    sigma = 0.0
    if snr_db is not None:
        sigma = float(np.sqrt(np.mean(px**2) / 10 ** (snr_db / 10)))
        px = px + sigma * rng.standard_normal(px.shape)
    roi = RoiSignal(px.astype(np.float32), 0, LinkParams(TS, esr * TSYM, TSYM))
    return roi, bits, c0, e, g * col_gain.mean(), o * col_gain.mean(), sigma


def bit_errors(res, bits, c0, edge=3):
    """Errors of the detector's bits against the truth, aligned by the detected bit timing."""
    off = (res.chip_start - c0) / (2 * P)
    sh = int(round(off))
    assert abs(off - sh) < 0.05, f"bit timing off by {off - sh:.3f} bits"
    k = np.arange(res.bits.size) + sh
    ok = (k >= 0) & (k < bits.size)
    ok[:edge] = False
    ok[res.bits.size - edge:] = False
    return int((res.bits[ok] != bits[k[ok]]).sum()), int(ok.sum())


def test_is_an_equalizer():
    eq = make_equalizer("mlse")
    assert isinstance(eq, MlseEqualizer) and isinstance(eq, Equalizer) and eq.name == "mlse"


@pytest.mark.parametrize("esr", [1.7, 3.3, 4.7, 6.7, 10.0])
def test_noiseless_zero_errors(esr):
    """Noiseless, random phase/gain/offset/column gains: 0 errors over >= 20,000 data bits per ESR."""
    rng = np.random.default_rng(int(esr * 10))
    eq = MlseEqualizer()
    errors = total = 0
    for _ in range(4):
        roi, bits, c0, e, g, o, _ = synth(esr, 5100, rng)
        res = eq.detect(roi)
        err, n = bit_errors(res, bits, c0)
        errors += err
        total += n
        assert abs(res.exposure_rows - e) < 1e-9 and res.memory_bits >= 2
        assert res.gain == pytest.approx(g, rel=1e-3) and res.offset == pytest.approx(o, abs=1e-3 * g)
    assert total >= 20_000
    assert errors == 0, f"{errors} errors in {total} bits at ESR {esr}"


@pytest.mark.parametrize("esr,n_bits", [(1.7, 10), (4.7, 9), (6.7, 8)])
def test_viterbi_equals_brute_force(esr, n_bits):
    """On short noisy sequences the Viterbi path is the argmin over all 2^n bit sequences."""
    rng = np.random.default_rng(int(esr * 100) + n_bits)
    e = esr * P
    for trial in range(5):
        c0 = -rng.uniform(0, 2 * P)
        n_rows = int(n_bits * 2 * P + c0 - e)  # every row's window lies inside bits 0..n-1
        t = np.arange(n_rows, dtype=float)
        bits = rng.integers(0, 2, n_bits)
        chips = np.stack([1 - bits, bits], -1).ravel().astype(float)
        g, o = 0.8, 0.1
        y = g * expo.integrate_rows(chips, c0, P, t, e) + o + 0.15 * rng.standard_normal(n_rows)
        tr = build_trellis(n_rows, e, P, c0)
        assert tr.n_bits == n_bits
        bm = branch_metrics(y, tr, g, o)
        vit, metric = viterbi(bm)
        # brute force with the full overlap matrix, independent of the trellis bookkeeping
        w = expo.overlap_matrix(t, e, c0, P, 2 * n_bits)
        allb = np.array(list(itertools.product([0, 1], repeat=n_bits)))
        allc = np.empty((allb.shape[0], 2 * n_bits))
        allc[:, 0::2] = 1 - allb
        allc[:, 1::2] = allb
        sse = (((y[None, :] - o) - g * allc @ w.T) ** 2).sum(axis=1)
        best = int(np.argmin(sse))
        assert np.array_equal(vit, allb[best]), f"trial {trial}: Viterbi {vit} != ML {allb[best]}"
        assert metric == pytest.approx(sse[best], rel=1e-9)
        llr, hard, m2 = max_log_bcjr(bm, 0.15**2)
        assert np.array_equal(hard, vit) and m2 == pytest.approx(metric, rel=1e-9)
        # max-log LLR of a bit = (best metric with the bit flipped - best metric) / (2 s^2)
        j = int(rng.integers(n_bits))
        flipped = sse[allb[:, j] != vit[j]].min()
        assert abs(llr[j]) == pytest.approx(min((flipped - sse[best]) / (2 * 0.15**2), 40.0), rel=1e-6)
        assert np.sign(llr[j]) == (1 if vit[j] else -1)


@pytest.mark.parametrize("esr", [1.7, 4.7, 8.0])
def test_branch_metrics_are_the_direct_sums_of_squares(esr):
    """The expanded form (sum d^2 - 2 g sum d m + g^2 sum m^2, the last kept per trellis and valid
    mask) against the residuals summed row by row, with invalid rows and a mask that changes."""
    rng = np.random.default_rng(5)
    e = esr * P
    tr = build_trellis(700, e, P, -rng.uniform(0, 2 * P))
    mean = tr.local_w @ tr.hyp_chips
    for valid in (None, rng.random(700) > 0.1, np.arange(700) > 40, None):
        y = rng.uniform(0, 1, 700)
        g, o = rng.uniform(0.3, 1.0), rng.uniform(0, 0.2)
        r = np.square((y[:, None] - o) - g * mean)
        if valid is not None:
            r[~valid] = 0.0
        want = np.array([r[a:b].sum(axis=0) for a, b in zip(tr.bit_slices[:-1], tr.bit_slices[1:])])
        got = branch_metrics(y, tr, g, o, valid)
        assert got.shape == want.shape and (got >= 0).all()
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_batched_path_metrics_equal_separate_viterbi_runs():
    """viterbi_metrics over arrays of different lengths gives each array's own traceback-free
    Viterbi metric (zero-padding a shorter one changes nothing), and refuses mixed widths."""
    rng = np.random.default_rng(6)
    bms = [rng.uniform(0, 5, (n, 16)) for n in (40, 41, 39, 41)]
    got = viterbi_metrics(bms)
    want = [viterbi(b, traceback=False)[1] for b in bms]
    np.testing.assert_array_equal(got, want)
    assert viterbi_metrics([]).size == 0
    with pytest.raises(ValueError, match="one 2S"):
        viterbi_metrics([bms[0], rng.uniform(0, 5, (40, 8))])


def test_timing_search_picks_the_loop_s_candidate():
    """The batched, cached timing search chooses the candidate a plain loop over build_trellis and
    viterbi chooses, frame after frame (the cached trellises are reused from the second frame)."""
    rng = np.random.default_rng(7)
    eq = MlseEqualizer()
    for esr in (1.7, 4.7, 6.7, 4.7):
        e = esr * P
        for _ in range(3):
            roi = synth(esr, 60, rng, snr_db=8)[0]
            y = roi.pixels.mean(axis=1).astype(float)
            v = np.ones(y.size, bool)
            g, o = eq._moment_affine(y, v, e, P, None)
            cands = -2 * P * (np.arange(eq.config.n_phase) + 0.5) / eq.config.n_phase
            metrics = [viterbi(branch_metrics(y, build_trellis(y.size, e, P, float(c)), g, o, v), traceback=False)[1]
                       for c in cands]
            assert eq._coarse_phase(y, v, e, P, g, o) == pytest.approx(float(cands[int(np.argmin(metrics))]))


def test_equalized_follows_the_target_convention():
    """values[i] is the chip level at the start of row i's window; each row's reliability lies in [0, 1]."""
    rng = np.random.default_rng(3)
    roi, bits, c0, e, *_ = synth(4.7, 300, rng)
    out = MlseEqualizer().equalize(roi)
    chips = np.stack([1 - bits, bits], -1).ravel().astype(float)
    want = expo.sample_levels(chips, c0, P, np.arange(roi.rows, dtype=float))
    assert out.values.shape == (roi.rows,) and out.values.dtype == np.float32
    assert np.all(np.abs(out.values - want) < 0.01)
    rel = MlseEqualizer().detect(roi).row_reliability
    assert rel.shape == (roi.rows,) and np.all((rel >= 0) & (rel <= 1))
    assert out.valid.all()


def test_known_channel_bound_and_soft_output_are_meaningful():
    """At a noisy SNR the estimated channel comes close to the known one; LLR magnitude predicts errors."""
    rng = np.random.default_rng(11)
    eq = MlseEqualizer()
    e_est = e_known = n = 0
    wrong_llr, right_llr = [], []
    for _ in range(3):
        roi, bits, c0, e, g, o, sigma = synth(4.7, 2000, rng, snr_db=2.0, gain=1.0, offset=0.0)
        res = eq.detect(roi)
        err, cnt = bit_errors(res, bits, c0)
        e_est += err
        n += cnt
        bound = eq.detect(roi, Channel(e, P, c0, g, o, sigma / 4))
        err_b, _ = bit_errors(bound, bits, c0)
        e_known += err_b
        k = np.arange(3, bound.bits.size - 3)
        wrong = bound.bits[k] != bits[k]
        wrong_llr += list(np.abs(bound.bit_llr[k][wrong]))
        right_llr += list(np.abs(bound.bit_llr[k][~wrong]))
    assert n >= 5_900
    assert 0 < e_known < 0.02 * n  # around the FEC limit, measurable
    assert e_est <= 1.5 * e_known + 5
    assert np.median(wrong_llr) < 0.3 * np.median(right_llr)


def test_bad_rows_and_tiny_input_never_give_nan():
    rng = np.random.default_rng(5)
    roi, *_ = synth(3.3, 200, rng, snr_db=10)
    px = roi.pixels.copy()
    px[50:60] = np.nan
    roi2 = RoiSignal(px, 0, roi.link)
    out = MlseEqualizer().equalize(roi2)
    assert np.all(np.isfinite(out.values)) and not out.valid[50:60].any()
    tiny = RoiSignal(np.ones((5, 16), np.float32), 0, roi.link)
    out = MlseEqualizer().equalize(tiny)
    assert np.all(np.isfinite(out.values)) and not out.valid.any() and out.warnings


def test_occ_sim_frames_decode_through_the_pipeline():
    """occ-sim frames, the lead's preprocessing and decoder, equalizer mlse: the truth packets come out."""
    from receiver.pipeline import FrameDecoder
    from receiver.tools.simulate import SimConfig, Simulator

    cfg = SimConfig(snr_db=15.0, channel="gray", seed=3, crop_x=700, crop_width=200,
                    link=LinkParams(exposure_us=633.0), source_rows=(0.02, 0.98))
    sim = Simulator(cfg)
    dec = FrameDecoder(cfg.scene(), equalizer="mlse")
    want = got = 0
    for k in range(10):
        r = dec.decode(sim.render(k))
        truth = {t["data_bits"] for t in sim.truth_packets(k)}
        want += len(truth)
        got += len(truth & {p.data_bits for p in r.packets})
    assert want >= 5 and got == want  # every packet wholly inside a frame is decoded


# -- issue 12, item 5: a packet lost near the source's bottom edge, or published a bit late -----------
def _long_run(exposure_us, snr_db, seed, n_frames):
    from receiver.phy.framing import Framing
    from receiver.pipeline import FrameDecoder
    from receiver.tools.scoring import score_packets
    from receiver.tools.simulate import SimConfig, simulate_frames

    cfg = SimConfig(link=LinkParams(TS, exposure_us), framing=Framing(data_bits=18), snr_db=snr_db,
                    source_rows=(0.05, 0.95), seed=seed).keep_columns(48)
    dec = FrameDecoder(cfg.scene(), equalizer="mlse")
    truth, got = [], []
    for frame, tr in simulate_frames(cfg, n_frames):
        truth += tr
        got += [p.to_dict() for p in dec.decode(frame).packets]
    return score_packets(truth, got), truth, got


@pytest.mark.parametrize("exposure_us, snr_db, seed, n_frames", [
    (380.0, 15.0, 1, 16),  # frames 6 and 15: the packet at rows 682 / 709 was lost (3 wrong bits at its end)
    (380.0, 30.0, 3, 12),  # frame 11: the packet at row 720.8 came out at 730.1 with wrong data
])
def test_packets_near_the_bottom_edge_are_found_once_at_their_row(exposure_us, snr_db, seed, n_frames):
    """Before the fix, mlse lost these mid-frame packets (its detector fitted the dark rows below the
    source as if they were chips, biasing the gain and the path's last bits) and the decoder published
    a copy of one shifted by a bit (its header followed by ones, its shifted trailer forgiven at the edge,
    both at |soft| = 1, the tie won by the later).  Bit counts: 18 data bits a packet, about 30 packets."""
    score, truth, got = _long_run(exposure_us, snr_db, seed, n_frames)
    assert score.bits >= 500, score.describe()
    assert score.errors == 0 and score.missed == 0 and score.false_packets == 0, score.describe()
    # every published packet lying wholly in the lit rows sits where a transmitted one does (to 2 rows)
    inside = [g for g in got if g["row"] > 0.05 * 1080 and g["row"] + 60 * P <= 0.95 * 1080]
    late = [g for g in inside if not any(abs(g["row_exact"] - t["row"]) < 2 and g["frame"] == t["frame"]
                                         for t in truth)]
    assert len(inside) >= 25 and not late, late


def _clipped(esr, n_bits, seed, share, snr_db=25.0):
    """``synth``'s ROI with every pixel over a level held at it, the level chosen so that ``share`` of the rows
    clip: a source brighter than the sensor's full scale.  Also the rows that clip (half their columns at it)."""
    rng = np.random.default_rng(seed)
    roi, bits, c0, e, g, o, sigma = synth(esr, n_bits, rng, snr_db=snr_db, gain=1.0, offset=0.05)
    top = float(np.quantile(roi.pixels.mean(axis=1), 1.0 - share))
    px = np.minimum(roi.pixels, top)
    rows = 2 * np.count_nonzero(px >= top, axis=1) >= px.shape[1]
    return RoiSignal(px, 0, roi.link, clipped=rows), rows, bits, c0


def test_censored_metric_charges_only_a_level_under_the_clip():
    from receiver.equalizers.mlse import censored_metrics

    tr = build_trellis(40, 2.0 * P, P, -0.3)
    hyp_levels = tr.local_w @ tr.hyp_chips  # (rows, 2**K), gain 1, offset 0
    y = np.full(40, 0.5)
    clipped = np.zeros(40, bool)
    clipped[12] = True
    cm = censored_metrics(y, tr, 1.0, 0.0, clipped)
    j = tr.row_bit[12]
    want = np.maximum(0.5 - hyp_levels[12], 0.0) ** 2
    assert np.allclose(cm[j], want) and not np.delete(cm, j, axis=0).any()
    assert (cm[j][hyp_levels[12] >= 0.5] == 0).all() and (cm[j][hyp_levels[12] < 0.4] > 0.01).all()


@pytest.mark.parametrize("esr", [2.0, 4.7, 6.7])
@pytest.mark.parametrize("share", [0.2, 0.6, 0.8])
def test_a_clipped_source_decides_only_what_its_rows_tell(esr, share):
    """A source clipped in 20-87 % of its rows, its clipped rows lower bounds (3 x 1,500 bits a case, 25 dB): no
    decided bit (|LLR| > 1) is wrong; a bit that only clipped rows see is left undecided (LLR 0, so a packet
    holding it fails the decoder's bit margin): at 20 % at least 97 % of the bits are decided, at 60 % 70 %.  The
    unclipped rows alone would not tell the bit phase apart (Manchester's one-chip ambiguity): the timing search
    needs the clipped ones too."""
    wrong = decided = n = 0
    for seed in range(3):
        roi, rows, bits, c0 = _clipped(esr, 1500, seed, share)
        res = MlseEqualizer().detect(roi)
        off = (res.chip_start - c0) / (2 * P)
        assert abs(off - round(off)) < 0.05, f"bit timing off by {off - round(off):.3f} bits"
        k = np.arange(res.bits.size) + int(round(off))
        ok = (k >= 3) & (k < bits.size - 3)
        sure = np.abs(res.bit_llr[ok]) > 1.0
        wrong += int((res.bits[ok][sure] != bits[k[ok]][sure]).sum())
        decided += int(sure.sum())
        n += int(ok.sum())
    assert n >= 4_400
    assert wrong == 0
    assert decided >= {0.2: 0.97, 0.6: 0.7, 0.8: 0.3}[share] * n


def test_a_source_clipped_flat_decides_nothing():
    roi, rows, *_ = _clipped(6.7, 600, 1, 0.995)
    assert rows.mean() > 0.98
    res = MlseEqualizer().detect(roi)
    assert res.bits.size == 0 and any("clips in" in w for w in res.warnings)
    out = MlseEqualizer().equalize(roi)
    assert np.all(out.values == 0.5)  # no chip leans either way: no packet can pass
