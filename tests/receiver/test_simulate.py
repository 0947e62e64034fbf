"""The capture simulator: SNR as requested, truth where the packets really are, every option
producing what it says, and ``occ-sim`` writing a capture the reader accepts."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from receiver.io.capture import open_capture, read_truth
from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.tools.simulate import (SimConfig, SimError, Simulator, decode_gamma, encode_gamma, main,
                               simulate_frames, write_capture)

SMALL = SimConfig().keep_columns(64)  # full height, 64 columns around the source: fast


def _measured_snr_db(sim: Simulator, k: int) -> float:
    cfg = sim.cfg
    img = sim.render(k).image
    plane = img if img.ndim == 2 else img[..., {"red": 0, "green": 1, "blue": 2}[cfg.channel]]
    full = 1.0 if cfg.float_frames else (1 << cfg.bit_depth) - 1
    rows, cols = sim.decoding_region()
    lin = decode_gamma(plane[rows, cols] / full, cfg.gamma)
    s = sim.linear_frame(k)[rows, cols]
    return 10 * np.log10(np.mean(s**2) / np.mean((lin - s) ** 2))


@pytest.mark.parametrize("snr,bit_depth,gamma,exp_us", [
    (10.0, 16, "srgb", 444.0), (20.0, 16, "srgb", 444.0), (20.0, 8, 2.2, 189.0), (3.0, 16, "srgb", 661.5),
])
def test_measured_camera_snr_matches_request(snr, bit_depth, gamma, exp_us):
    cfg = replace(SMALL, snr_db=snr, bit_depth=bit_depth, gamma=gamma, link=LinkParams(exposure_us=exp_us))
    sim = Simulator(cfg)
    for k in range(3):  # noise calibrated on frame 0, checked on fresh frames too
        assert abs(_measured_snr_db(sim, k) - snr) < 0.5


def test_noise_is_in_every_pixel_and_independent_per_frame():
    sim = Simulator(replace(SMALL, snr_db=20.0, channel="gray", bit_depth=16))
    a, b = sim.render(0).image.astype(float), sim.render(1).image.astype(float)
    bg = a[:50]  # above the source: background with noise
    assert bg.std() > 0
    assert not np.array_equal(a[:50], b[:50])


def _chip_centres(sim: Simulator, row: float) -> np.ndarray:
    n = sim.cfg.framing.chips
    return row + (np.arange(n) + 0.5) * sim.chip_us / sim.ts


@pytest.mark.parametrize("crop_y,ppm", [(0, 0.0), (37, 0.0), (0, 400.0)])
def test_truth_rows_are_where_the_header_starts(crop_y, ppm):
    """Very short exposure, noiseless, linear: the stored rows show the chips themselves."""
    cfg = replace(SMALL, link=LinkParams(exposure_us=1.0), snr_db=None, extinction=0.0, gamma=1.0,
                  float_frames=True, channel="gray", source_rows=(0.0, 1.0), falloff_v=0.0,
                  crop_y=crop_y, crop_height=1080 - crop_y - 11, tx_ppm=ppm, seed=3)
    sim = Simulator(cfg)
    fr = cfg.framing
    n_checked = 0
    for frame, truth in simulate_frames(cfg, 8):
        col = frame.image[:, sim.decoding_cols[0]:sim.decoding_cols[1]].mean(axis=1)
        on = col > 0.5 * col.max()
        for t in truth:
            row = t["row"]
            assert 0 <= row and row + fr.chips * sim.chip_us / sim.ts <= frame.image.shape[0]
            # IEEE 802.3: header bit 1 = chips (0, 1), so the header's first rising edge is one chip in
            i0 = int(np.floor(row))
            edge = i0 + int(np.argmax(on[i0:]))
            assert abs(edge - (row + sim.chip_us / sim.ts)) <= 1.0
            # and every chip of the packet is where the truth says
            chips = on[np.floor(_chip_centres(sim, row)).astype(int)].astype(np.uint8)
            bits = np.frombuffer(t["data_bits"].encode(), np.uint8) - 48
            np.testing.assert_array_equal(chips, fr.packet_chips(bits))
            n_checked += 1
    assert n_checked >= 4


def test_truth_lists_exactly_the_packets_inside_the_lit_rows():
    sim = Simulator(replace(SMALL, snr_db=None))
    a, b = sim.lit_rows
    span = sim.cfg.framing.chips * sim.chip_us / sim.ts
    starts = []
    for k in range(30):
        for t in sim.truth_packets(k):
            assert a <= t["row"] and t["row"] + span <= b
            starts.append(t["row"])
        # the packet before the first listed one (or the next) is not wholly inside
        tau0 = sim.row0_start_us(k)
        pkt = sim.cfg.framing.chips * sim.chip_us
        all_rows = (sim.t0_us + np.arange(-5000, 5000) * pkt - tau0) / sim.ts
        inside = (all_rows >= a) & (all_rows + span <= b)
        assert inside.sum() == len(sim.truth_packets(k))
    assert len(starts) >= 5


def test_crop_y_shifts_truth_rows_consistently():
    full = Simulator(replace(SMALL, snr_db=None))
    crop = Simulator(replace(SMALL, snr_db=None, crop_y=100, crop_height=900))
    pairs = 0
    for k in range(20):
        f = {t["data_bits"]: t["row"] for t in full.truth_packets(k)}
        for t in crop.truth_packets(k):
            if t["data_bits"] in f:
                assert t["row"] == pytest.approx(f[t["data_bits"]] - 100, abs=1e-3)
                pairs += 1
    assert pairs >= 3
    np.testing.assert_allclose(crop.linear_frame(2), full.linear_frame(2)[100:1000])


@pytest.mark.parametrize("mode", ["on", "off"])
def test_nothing_transmitted(mode):
    cfg = replace(SMALL, transmit=mode, snr_db=None, falloff_v=0.0, bit_depth=16, channel="gray")
    sim = Simulator(cfg)
    a, b = sim.lit_rows
    c0, c1 = sim.decoding_cols
    for frame, truth in simulate_frames(cfg, 3):
        assert truth == []
        region = frame.image[a:b, c0:c1].astype(float)
        assert np.ptp(region, axis=0).max() <= 1  # no modulation down the rows
    lit = Simulator(replace(cfg, transmit="on")).render(0).image[a:b, c0:c1].mean()
    dark = Simulator(replace(cfg, transmit="off")).render(0).image[a:b, c0:c1].mean()
    bg = sim.render(0).image[:a].mean()
    assert lit > 3 * dark
    assert dark == pytest.approx(bg, rel=1e-3)  # LED off: the source shows only the background
    # the same noise as a transmitting capture
    noisy = Simulator(replace(SMALL, transmit=mode, snr_db=10.0))
    ref = Simulator(replace(SMALL, snr_db=10.0))
    assert noisy.read_var == pytest.approx(ref.read_var)


def test_transmitting_frames_are_modulated():
    cfg = replace(SMALL, snr_db=None, falloff_v=0.0, bit_depth=16, channel="gray")
    sim = Simulator(cfg)
    a, b = sim.lit_rows
    col = sim.render(0).image[a:b, sim.decoding_cols[0]].astype(float)
    assert np.ptp(col) > 0.1 * col.max()


@pytest.mark.parametrize("channel,plane", [("red", 0), ("green", 1), ("blue", 2)])
def test_channel_carries_the_signal(channel, plane):
    cfg = replace(SMALL, channel=channel, snr_db=None, gamma=1.0, bit_depth=16)
    sim = Simulator(cfg)
    img = sim.render(0).image
    assert img.ndim == 3 and img.shape == (1080, 64, 3) and img.dtype == np.uint16
    rows, cols = sim.decoding_region()
    means = img[rows, cols].reshape(-1, 3).mean(axis=0)
    assert int(np.argmax(means)) == plane
    others = [p for p in range(3) if p != plane]
    np.testing.assert_allclose(means[others] / means[plane], cfg.other_planes, rtol=0.01)


@pytest.mark.parametrize("bit_depth,float_frames,dtype,top", [
    (8, False, np.uint8, 255), (10, False, np.uint16, 1023), (16, False, np.uint16, 65535),
    (8, True, np.float32, 1.0)])
def test_bit_depth_and_gamma(bit_depth, float_frames, dtype, top):
    for gamma in ("srgb", 2.2, 1.0):
        cfg = replace(SMALL, snr_db=None, bit_depth=bit_depth, float_frames=float_frames, gamma=gamma,
                      channel="gray", peak=1.0, background=0.0, extinction=0.0, falloff_h=0.0, falloff_v=0.0,
                      transmit="on")
        sim = Simulator(cfg)
        img = sim.render(0).image
        assert img.dtype == dtype and img.ndim == 2
        expect = encode_gamma(sim.linear_frame(0), gamma) * top
        np.testing.assert_allclose(img.astype(float), expect, atol=0.5 if top > 1 else 1e-6)
        assert img.max() == pytest.approx(top)


def test_gamma_round_trip():
    x = np.linspace(0, 1, 1001)
    for g in ("srgb", 2.2, 1.8, 1.0):
        np.testing.assert_allclose(decode_gamma(encode_gamma(x, g), g), x, atol=1e-9)
    assert encode_gamma(np.array([0.5]), "srgb")[0] == pytest.approx(0.7354, abs=1e-4)


def test_deterministic_from_seed():
    a = [f.image for f, _ in simulate_frames(replace(SMALL, seed=5), 2)]
    b = [f.image for f, _ in simulate_frames(replace(SMALL, seed=5), 2)]
    c = [f.image for f, _ in simulate_frames(replace(SMALL, seed=6), 2)]
    for x, y, z in zip(a, b, c):
        np.testing.assert_array_equal(x, y)
        assert not np.array_equal(x, z)


def test_given_payloads_are_cycled():
    fr = Framing(data_bits=6, stuff_every=3)
    cfg = replace(SMALL, framing=fr, payloads=("000000", "101101"), snr_db=None)
    truth = [t for _, ts in simulate_frames(cfg, 3) for t in ts]
    assert {t["data_bits"] for t in truth} == {"000000", "101101"}
    rows = sorted(t["row"] for t in truth if t["frame"] == 0)
    period = fr.chips * cfg.link.symbol_us / cfg.link.row_period_us
    np.testing.assert_allclose(np.diff(rows), period, atol=1e-3)  # back to back


def test_write_capture_records_declared_exposure_and_crop(tmp_path):
    cfg = replace(SMALL, declared_exposure_us=400.0, crop_y=20, crop_height=1000)
    write_capture(cfg, 2, tmp_path)
    cap = open_capture(tmp_path)
    assert cap.scene.link.exposure_us == 400.0
    assert cap.raw["true_exposure_us"] == 444.0
    assert (cap.scene.crop_x, cap.scene.crop_y) == (cfg.crop_x, 20)
    assert cfg.crop_x == cfg.source_center_col - 32
    assert (cap.scene.width, cap.scene.height) == (64, 1000)
    truth = read_truth(tmp_path)
    assert truth["true_exposure_us"] == 444.0 and truth["declared_exposure_us"] == 400.0
    assert all(t["frame"] in (0, 1) for t in truth["packets"])
    frames = list(cap)
    ref = [f.image for f, _ in simulate_frames(cfg, 2)]
    for f, r in zip(frames, ref):
        np.testing.assert_array_equal(f.image, r)
    assert cap.timestamps_ns == [0, 33333333]


def test_float_frames_are_npy(tmp_path):
    write_capture(replace(SMALL, float_frames=True), 1, tmp_path)
    assert (tmp_path / "frame_000000.npy").exists()
    assert open_capture(tmp_path).read_frame(0).image.dtype == np.float32
    with pytest.raises(SimError, match="NPY"):
        write_capture(replace(SMALL, float_frames=True), 1, tmp_path / "x", fmt="png")


@pytest.mark.parametrize("kw,message", [
    ({"channel": "purple"}, "channel must be one of"),
    ({"bit_depth": 9}, "bit_depth must be 8, 10, 12 or 16"),
    ({"source_rows": (0.8, 0.2)}, "source_rows"),
    ({"transmit": "maybe"}, "transmit must be one of"),
    ({"payloads": ("0101",)}, "must be 42 characters"),
    ({"crop_x": 1900, "crop_width": 64}, "does not fit the sensor width"),
    ({"fps": 60.0, "link": LinkParams(row_period_us=18.904)}, "longer than a frame"),
])
def test_bad_config(kw, message):
    with pytest.raises(SimError, match=message):
        SimConfig(**kw)


def test_occ_sim_cli(tmp_path, capsys):
    out = tmp_path / "cap"
    assert main([str(out), "-n", "2", "--keep-columns", "64", "--snr-db", "15", "--bit-depth", "16",
                 "--declared-exposure-us", "420", "--channel", "gray", "--seed", "4"]) == 0
    err = capsys.readouterr().err
    assert "wrote 2 frames 64x1080" in err and "SNR 15 dB" in err
    cap = open_capture(out)
    assert cap.scene.link.exposure_us == 420.0 and cap.scene.bit_depth == 16
    assert cap.read_frame(1).image.dtype == np.uint16
    assert json.loads((out / "truth.json").read_text())["snr_db"] == 15.0
    with pytest.raises(SystemExit):
        main([str(out), "-n", "1"])  # refuses to overwrite without --force
    assert "--force" in capsys.readouterr().err
    assert main([str(out), "-n", "1", "--force", "--keep-columns", "64", "-q"]) == 0
    assert len(open_capture(out)) == 1
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    assert "camera-domain SNR" in capsys.readouterr().out


def test_full_frame_defaults_are_the_papers_link():
    cfg = SimConfig()
    sim = Simulator(cfg)
    assert (cfg.out_width, cfg.out_height) == (1920, 1080)
    assert cfg.link.esr == pytest.approx(4.698, abs=1e-3)
    a, b = sim.lit_rows
    assert (b - a) / 1080 == pytest.approx(0.75, abs=0.01)
    assert sim.decoding_cols[1] - sim.decoding_cols[0] == 16
    assert cfg.source_center_col != 1920 // 2
    frame = sim.render(0)
    assert frame.image.shape == (1080, 1920, 3) and frame.image.dtype == np.uint8
