"""The per-frame fast paths of issue 8 compute what the straightforward code computes.

Each fast path (a selection network instead of a sort, partial sorts instead of
percentiles, a cached least-squares operator, OpenCV's table lookup, running sums
instead of rendered templates, a header check before the full decode, sync lags
restricted to packets that fit) is checked against a plain reference written here.
"""

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from receiver import decoder as D
from receiver.phy import exposure
from receiver.frontend import preprocess as P
from receiver.equalizers import windows as win
from receiver.equalizers.base import Equalized
from receiver.phy.gamma import decode_gamma
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, simulate_frames
from receiver.types import SceneInfo

RNG = np.random.default_rng(8)


@pytest.mark.parametrize("dtype", [np.float64, np.float32], ids=["selection-network", "opencv"])
def test_running_medians_are_the_sliding_median_exactly(dtype):
    """float32 rows (the ROI's) go through OpenCV's median filter, others through the selection network:
    both the sliding median of np.median, ties and edges included, on 400 rows each, 2 to 1,100 long."""
    for trial in range(400):
        n = int(RNG.integers(2, 80)) if trial % 5 else int(RNG.integers(80, 1100))
        x = (RNG.integers(0, 4, n) if trial % 2 else RNG.standard_normal(n)).astype(dtype)  # ties and none
        for k, f in ((5, P.running_median5), (3, P.running_median3)):
            ref = np.median(sliding_window_view(np.pad(x, k // 2, mode="edge"), k), axis=1).astype(dtype)
            got = f(x)
            assert got.dtype == dtype and np.array_equal(got, ref), (k, n)
    if dtype == np.float32:  # a row holding NaN is not OpenCV's: the network's result, NaN where numpy has it
        x = RNG.standard_normal(50).astype(dtype)
        x[20] = np.nan
        assert P._opencv_median(x, 5) is None


def test_percentiles_match_numpy():
    for trial in range(400):
        n = int(RNG.integers(1, 300))
        x = RNG.standard_normal(n) if trial % 3 else RNG.integers(0, 5, n).astype(float)
        qs = [1, 50, 90, 99, float(RNG.uniform(0, 100))]
        assert np.allclose(P.percentiles(x, qs), [np.percentile(x, q) for q in qs], rtol=0, atol=1e-12)


@pytest.mark.parametrize("n", [60, 500, 1036])
def test_falloff_fit_matches_polyfit(n):
    level = 0.5 + 0.2 * np.cos(np.linspace(0, 2, n)) + 0.01 * RNG.standard_normal(n)
    box = max(3, int(round(8 * 5.0)))
    # the centred moving average, ends normalised over the rows they have
    sm = np.array([level[max(0, i - box // 2): min(n, i + box - box // 2)].mean() for i in range(n)])
    x = np.linspace(-1, 1, n)
    deg = int(min(4, max(0, n // (4 * box))))
    core = slice(box // 2, n - box // 2) if n > 2 * box else slice(None)
    ref = np.polynomial.polynomial.polyval(x, np.polynomial.polynomial.polyfit(x[core], sm[core], deg))
    ref = np.maximum(ref, 0.2 * max(ref.max(), 1e-6))
    assert np.allclose(P.falloff_profile(level, 5.0, 4), ref, rtol=0, atol=1e-12)


def test_column_search_band_sums_match_cumulative_sums():
    rng = np.random.default_rng(5)
    lin = (0.1 * rng.random((200, 60))).astype(np.float32)
    lin[:, 20:24] += 0.3 * np.sin(np.arange(200) / 2.0)[:, None]  # a modulated band
    d = np.diff(lin, axis=0)
    prod = d[:, :-1] * d[:, 1:]
    k = 4  # 16 columns sampled every 4th
    cs = np.cumsum(np.insert(prod.astype(np.float64), 0, 0.0, axis=1), axis=1)
    bandsum = cs[:, k:] - cs[:, :-k]
    m = bandsum.mean(axis=0)
    best = int(np.argmax(m))
    col, modulated, z = P.find_columns(lin, 16, 4, 6.0)
    assert best in (18, 19, 20) and col == best * 4 and modulated
    assert z == pytest.approx(m[best] / bandsum.std(axis=0)[best] * np.sqrt(bandsum.shape[0]), rel=1e-4)


@pytest.mark.parametrize("gamma", ["srgb", 2.2, 1.0])
def test_lookup_table_paths_agree(gamma):
    # the reference: the inverse gamma of every code, black level removed (receiver.phy.gamma)
    def table(full, black):
        return decode_gamma((np.arange(full + 1) - black) / (full - black), gamma).astype(np.float32)

    lin = P.Linearizer(SceneInfo(gamma=gamma, black_level=16))
    img = RNG.integers(0, 256, (120, 300, 3), dtype=np.uint8)
    lut = table(255, 16)
    for view in (img[:, 5:21, 1], img[..., 1][:, ::4], img[:, 3, 1], img[..., 0]):
        out = lin(view)
        assert out.dtype == np.float32 and np.array_equal(out, lut[view])
    wide = P.Linearizer(SceneInfo(gamma=gamma, bit_depth=12))
    u = RNG.integers(0, 5000, (50, 16)).astype(np.uint16)  # codes above 4095 are clipped to it
    assert np.array_equal(wide(u), table(4095, 0)[np.minimum(u, 4095)])


def test_one_pass_zscore_matches_the_two_pass_definition():
    x = (RNG.random((5, 256, 16)) * 0.3 + 0.2).astype(np.float32)
    x[2] = 0.5  # a flat window
    ref = (x - x.mean(axis=(1, 2), keepdims=True)) / np.maximum(x.std(axis=(1, 2), keepdims=True), 1e-6)
    z, ok = win.zscore_windows(x)
    assert np.array_equal(z, ref.astype(np.float32)) and ok.tolist() == [True, True, False, True, True]


@pytest.mark.parametrize("n_rows", [200, 256, 700, 1036, 1656])
def test_planned_merge_is_the_cross_fade(n_rows):
    # the CAE's merge of a layout's windows as one weighted count (cached per ROI height) gives the
    # loop's cross-fade: every row the weighted mean of the windows over it, the ROI's ends unfaded
    starts = win.window_starts(n_rows, 256)
    weights = win.window_weights(starts, n_rows, 256)
    out = RNG.random((len(starts), 256)).astype(np.float32)
    ref = win.merge(out, starts, n_rows, weights)
    got = win.merge_planned(out, win.merge_plan(starts, n_rows, weights), n_rows)
    assert got.shape == (n_rows,)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


def reference_retime(dec: D.PacketDecoder, v, start, soft):
    """Every shifted packet waveform rendered row by row, correlated with the signal; the first best shift."""
    cfg, n = dec.config, dec.link.rows_per_chip
    chips = dec.framing.packet_chips(dec.framing.destuff((soft[dec._payload] > 0).astype(np.uint8)).data)
    lo = int(max(0, np.floor(start - cfg.retime_span - 1)))
    hi = int(min(v.size, np.ceil(start + len(chips) * n + cfg.retime_span + 1)))
    seg = v[lo:hi] - v[lo:hi].mean()
    shifts = np.arange(-cfg.retime_span, cfg.retime_span + 1e-9, cfg.retime_step)
    rel = np.arange(hi - lo, dtype=np.float64)[None, :] - (start + shifts - lo)[:, None]
    tpl = exposure.sample_levels(chips, 0.0, n, rel)
    tpl -= tpl.mean(axis=1, keepdims=True)
    r = tpl @ seg / np.sqrt((tpl * tpl).sum(axis=1) * (seg @ seg))
    return float(start + shifts[int(np.flatnonzero(r >= r.max() - 1e-12)[0])]), r


@pytest.mark.parametrize("symbol_us", [94.5, 60.0, 120.3])
def test_retime_by_running_sums_matches_rendered_templates(symbol_us):
    fr = Framing()
    dec = D.PacketDecoder(LinkParams(exposure_us=444.0, symbol_us=symbol_us), fr)
    span = fr.chips * dec.link.rows_per_chip
    for t in range(100):
        v = RNG.random(int(span) + 60)
        start = float(RNG.uniform(0, v.size - span - 2))
        soft = RNG.standard_normal(fr.line_bits)
        ref, r = reference_retime(dec, v, start, soft)
        got = dec._retime(v, start, soft)
        # equal, or an exact tie of the reference's correlation (floating noise picks among equals)
        k = int(round((got - start - dec.config.retime_span * -1) / dec.config.retime_step))
        assert got == ref or abs(r[k] - r.max()) < 1e-12


def test_retime_of_many_packets_in_one_batch_is_each_packets_own():
    """Packets re-timed together (different starts, segments clipped at either end of the signal) get the
    starts each gets alone, on 50 random signals of 2-9 packets."""
    fr = Framing()
    dec = D.PacketDecoder(LinkParams(exposure_us=444.0), fr)
    span = fr.chips * dec.link.rows_per_chip
    for t in range(50):
        v = RNG.random(int(3 * span))
        k = int(RNG.integers(2, 10))
        starts = np.concatenate([[0.3, v.size - span - 0.2], RNG.uniform(0, v.size - span, k - 2)])
        soft = RNG.standard_normal((k, fr.line_bits))
        got = dec._retime_batch(v, starts, soft)
        assert got.tolist() == [dec._retime(v, float(s), sf) for s, sf in zip(starts, soft)]


@pytest.mark.parametrize("fr", [Framing(), Framing(header="1111", data_bits=40, stuff_every=4, trailer="01")],
                         ids=["paper", "other"])
def test_packet_data_and_chips_read_from_soft_bits_match_the_framing(fr):
    """The data bits and the re-stuffed chips (which the re-timing correlates) are taken from the soft bits
    without a round trip through the framing: an ideal signal of three back-to-back packets decodes to the
    middle payload, at its start to within the row grid, for 30 random payloads and starts per framing."""
    link = LinkParams()
    dec = D.PacketDecoder(link, fr)
    n = link.rows_per_chip
    for t in range(30):
        data = [RNG.integers(0, 2, fr.data_bits).astype(np.uint8) for _ in range(3)]
        chips = np.concatenate([fr.packet_chips(d) for d in data]).astype(float)
        start = float(RNG.uniform(20, 40))
        v = exposure.sample_levels(chips, start - fr.chips * n, n, np.arange(int(3 * fr.chips * n) - 40, dtype=float))
        res = dec.decode(Equalized(values=v.astype(np.float32), valid=np.ones(v.size, bool)), 0, 0)
        middle = [p for p in res.packets if abs(p.row_exact - start) < 1.0]
        assert len(middle) == 1, (t, [p.row_exact for p in res.packets], start)
        assert middle[0].data_bits == "".join(map(str, data[1]))
        # on a row grid every start between the same chip-edge rows fits equally: within one row
        assert -1.0 < middle[0].row_exact - start <= dec.config.retime_step


def equalized_rois(equalizer="none", n=16, snr_db=12.0, exposure_us=444.0):
    cfg = SimConfig(link=LinkParams(exposure_us=exposure_us), snr_db=snr_db, seed=3,
                    source_rows=(0.03, 0.97)).keep_columns(64)
    fd = FrameDecoder(cfg.scene(), equalizer=equalizer)
    out = []
    for frame, _ in simulate_frames(cfg, n):
        pre = fd.preprocessor.process(frame)
        if pre.roi is not None:
            eq, _ = fd.equalizer_for(cfg.link)
            out.append((eq.equalize(pre.roi), pre.roi))
    return cfg, out


def packets(res):
    return [(p.data_bits, p.row_exact, p.score) for p in res.packets]


@pytest.mark.parametrize("equalizer,snr_db", [("none", 12.0), ("none", 25.0), ("mlse", 8.0)])
def test_header_check_first_and_restricted_lags_change_no_packet(equalizer, snr_db):
    cfg, rois = equalized_rois(equalizer, snr_db=snr_db)
    fast = D.PacketDecoder(cfg.link, cfg.framing)
    # the plain decoder: no header pre-check, sync correlated over every lag
    plain = D.PacketDecoder(cfg.link, cfg.framing, D.DecodeConfig(exhaustive=True))
    found = 0
    for eq, roi in rois:
        a = fast.decode(eq, roi.row0, 0, lit=roi.lit)
        b = plain.decode(eq, roi.row0, 0, lit=roi.lit)
        assert packets(a) == packets(b) and a.candidates == b.candidates
        found += len(a.packets)
    assert found > 0


def test_paper_configuration_runs_six_windows():
    starts = win.window_starts(1036, 256, count=6)
    assert len(starts) == 6 and starts[0] == 0 and starts[-1] == 1036 - 256
    assert len(win.window_starts(1036, 256)) == 5  # as few as cover the rows with their overlaps
    assert len(win.window_starts(1036, 256, count=2)) == 5  # never fewer than coverage needs


def test_brightness_fallback_keeps_the_columns_in_use_on_a_wide_source():
    rng = np.random.default_rng(2)
    lin = 0.05 + 0.002 * rng.standard_normal((300, 120))  # every 4th column of a 480-column frame
    lin[:, 40:80] += 0.5  # a wide, steady (unmodulated) source: columns 160..319 of the frame
    lin[:, 60] += 0.01  # the brightest spot, a little right of where the ROI sits
    free, modulated, _ = P.find_columns(lin, 16, 4, 6.0)
    assert not modulated and 160 <= free <= 320 - 16
    kept, _, _ = P.find_columns(lin, 16, 4, 6.0, prefer=200)
    assert kept == 200  # nearly as bright as the brightest: no move
    moved, _, _ = P.find_columns(lin, 16, 4, 6.0, prefer=20)
    assert moved == free  # off the source: moves to it


def test_cae_output_needs_the_header_alone_only_at_the_source_top():
    """A CAE restores the trailer before each header: sync on the header alone only near the top edge
    (its default) finds every packet that the search everywhere finds, on 24 frames of two scenes."""
    for exposure_us, snr_db in ((444.0, 10.0), (633.0, 15.0)):
        # the per-exposure cae1d-lite-int8: the scene-general `cae` is validated only up to ESR 3.3 (docs/training.md)
        cfg, rois = equalized_rois("cae1d-lite-int8", n=24, snr_db=snr_db, exposure_us=exposure_us)
        edge_only = D.PacketDecoder(cfg.link, cfg.framing)
        everywhere = D.PacketDecoder(cfg.link, cfg.framing, D.DecodeConfig(header_only_everywhere=True))
        found = 0
        for eq, roi in rois:
            assert eq.sync_on_header_alone is False
            a = edge_only.decode(eq, roi.row0, 0, lit=roi.lit)
            b = everywhere.decode(eq, roi.row0, 0, lit=roi.lit)
            assert [p.data_bits for p in a.packets] == [p.data_bits for p in b.packets]
            assert a.candidates <= b.candidates
            found += len(a.packets)
        assert found >= 10


def test_a_modulated_wide_source_keeps_its_columns():
    """On a source wider than the ROI the best band's modulation wanders with the noise: the search at
    column stride 4 found the bands at 792 and 812 in turn on the bench's frames, and each move restarted
    the averaged light profile (and the ambient average), so the lit rows and fall-off were fitted again
    on 36 frames of 180 instead of 22.  The columns in use stay while their modulation is 80 % of the
    best band's; a source that moves away is still followed."""
    rng = np.random.default_rng(5)
    chips = rng.integers(0, 2, 300).astype(np.float32)
    rows = np.repeat(chips, 2)[:300, None]  # a modulated source: every column's rows change together
    lin = 0.05 + 0.01 * rng.standard_normal((300, 120)).astype(np.float32)
    gain = np.zeros(120, np.float32)
    gain[40:80] = 1.0 - 0.5 * ((np.arange(40) - 19.5) / 20.0) ** 2  # wide, brightest in its middle
    lin += 0.4 * rows * gain[None, :]
    best, modulated, _ = P.find_columns(lin, 16, 4, 6.0)
    assert modulated and 160 <= best <= 320 - 16
    near = best + 12  # three sampled columns over: a little less modulated than the best
    assert P.find_columns(lin, 16, 4, 6.0, prefer=near, stay=P.STAY_MODULATED)[0] == near
    assert P.find_columns(lin, 16, 4, 6.0, prefer=near)[0] == best  # without stay: the best band
    assert P.find_columns(lin, 16, 4, 6.0, prefer=300, stay=P.STAY_MODULATED)[0] == best  # its edge: moves
    assert P.find_columns(lin, 16, 4, 6.0, prefer=20, stay=P.STAY_MODULATED)[0] == best  # off the source


def test_the_bench_scene_fits_its_geometry_at_its_cadence(monkeypatch):
    """The same 12 full 1920x1080 frames decoded in turn (occ-rx bench's scene, 210 us, 20 dB), 180 frames:
    the ROI keeps its columns, and the lit rows and fall-off are fitted again only every
    ``geometry_every`` frames (and on the first few, while the averaged profile is young)."""
    from receiver.tools import bench

    scene, frames = bench.synth_frames(210.0, 20.0, 12)
    pre = P.Preprocessor(scene, bench.bench_preprocess_config())
    calls = []
    real = P.find_lit_rows
    monkeypatch.setattr(P, "find_lit_rows", lambda *a, **k: calls.append(1) or real(*a, **k))
    cols = set()
    refits = 0
    for i in range(180):
        r = pre.process(frames[i % 12])
        assert r.roi is not None
        cols.add(r.col0)
        refits += pre._geometry_age == 0
    assert max(cols) - min(cols) <= 4, cols
    every = pre.config.geometry_every
    assert refits <= 180 // (every + 1) + 4, refits  # 22 here; 36 when the columns moved
