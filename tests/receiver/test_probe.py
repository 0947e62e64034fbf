"""occ-rx probe: row period and true exposure from a square wave or a packet stream, config lines, preview."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from receiver.io.capture import CaptureWriter
from receiver.phy import exposure as expo
from receiver.phy.gamma import encode_gamma
from receiver.phy.link import LinkParams
from receiver.types import Frame, SceneInfo


def square_wave_capture(path, hz: float, ts_us: float, exposure_us: float, frames: int = 6, snr_sd: float = 0.01,
                        steady: bool = False, bright: float = 1.0):
    """A capture of an LED driven by a square wave: the exposure integral of receiver.phy, 8-bit sRGB."""
    h, w = 1080, 64
    rng = np.random.default_rng(4)
    half = 1e6 / (2 * hz)
    scene = SceneInfo(link=LinkParams(row_period_us=18.904, exposure_us=444.0, symbol_us=94.5), width=w,
                      height=h, gamma="srgb", channel="gray")
    lit = slice(60, 1020)
    with CaptureWriter(path, scene) as wr:
        for k in range(frames):
            t0 = k * 1e6 / 30.0
            n = int((h * ts_us + exposure_us) / half) + 4
            chips = (np.arange(n) % 2 == 0).astype(float)
            start = -half * (1 + (t0 % (2 * half)) / (2 * half))
            rows = expo.integrate_rows(chips, start, half, np.arange(h) * ts_us, exposure_us)
            if steady:
                rows = np.ones(h)
            lin = np.full((h, w), 0.03)
            lin[lit, 20:44] = 0.05 + bright * 0.6 * (0.05 + 0.95 * rows[lit, None])
            lin += rng.standard_normal(lin.shape) * snr_sd
            img = np.rint(encode_gamma(np.clip(lin, 0.0, 1.0), "srgb") * 255).astype(np.uint8)
            wr.write(Frame(image=img, index=k, timestamp_ns=int(t0 * 1e3)))
    return path


def run_probe(*args):
    return subprocess.run([sys.executable, "-m", "receiver.service.cli", "probe", *args], capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("ts_us,exposure_us", [(18.904, 300.0), (29.0, 150.0)])
def test_probe_measures_row_period_and_exposure(tmp_path, ts_us, exposure_us):
    cap = square_wave_capture(tmp_path / "sq", hz=1000.0, ts_us=ts_us, exposure_us=exposure_us)
    png = tmp_path / "preview.png"
    r = run_probe("--capture", str(cap), "--square-hz", "1000", "--preview", str(png))
    assert r.returncode == 0, r.stderr
    cfg = dict(line.split(" = ") for line in r.stdout.splitlines() if " = " in line and not line.startswith("#"))
    assert float(cfg["row-period-us"]) == pytest.approx(ts_us, rel=0.002)  # 0.2 %
    assert float(cfg["exposure-us"]) == pytest.approx(exposure_us, rel=0.03)
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] == 1080 and img.shape[1] == 64 + 320
    assert (img[:, :64, 1] > 200).any()  # the green ROI box is drawn on the frame
    assert (img[500, 64:, 0] > 200).any() or (img[:, 64:, 0] > 200).sum() > 500  # the band signal plotted
    assert "warning" not in r.stdout + r.stderr


def test_probe_warns_of_a_source_at_full_scale(tmp_path):
    """The LED at 2.5 times the light that fills the sensor: most rows clip, and the square-wave fit (linear rows)
    would read the exposure off; the probe says so, with the share."""
    cap = square_wave_capture(tmp_path / "sq", hz=1000.0, ts_us=18.904, exposure_us=300.0, bright=2.5)
    r = run_probe("--capture", str(cap), "--square-hz", "1000", "--preview", str(tmp_path / "p.png"))
    assert "warning: the source is at full scale in" in r.stdout and "lower the exposure or the gain" in r.stderr


def test_probe_camera_model_agrees_or_is_a_clear_error(tmp_path):
    cap = square_wave_capture(tmp_path / "sq", hz=1000.0, ts_us=18.904, exposure_us=300.0)
    r = run_probe("--capture", str(cap), "--square-hz", "1000", "--camera-model", "imx219-1080p",
                  "--preview", str(tmp_path / "p.png"))
    assert r.returncode == 0, r.stderr
    assert '# camera-model = "imx219-1080p"' in r.stdout
    r = run_probe("--capture", str(cap), "--square-hz", "1000", "--camera-model", "imx999-4k")
    assert r.returncode == 2 and "unknown camera model 'imx999-4k'" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_probe_without_a_square_wave_is_a_clear_error(tmp_path):
    cap = square_wave_capture(tmp_path / "steady", hz=1000.0, ts_us=18.904, exposure_us=300.0, steady=True)
    r = run_probe("--capture", str(cap), "--square-hz", "1000", "--preview", str(tmp_path / "p.png"))
    assert r.returncode == 2 and "no bands" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    r = run_probe("--capture", str(tmp_path / "nothing-here"), "--square-hz", "1000")
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr


def test_probe_on_a_packet_stream(tmp_path):
    out = tmp_path / "pk"
    subprocess.run([sys.executable, "-m", "receiver.tools.simulate", str(out), "-n", "4", "--keep-columns", "64",
                    "-q", "--source-rows", "0.03", "0.97", "--exposure-us", "312", "--row-period-us", "20.0",
                    "--snr-db", "25"], check=True, timeout=300)
    r = run_probe("--capture", str(out), "--packets", "--symbol-us", "94.5", "--preview", str(tmp_path / "p.png"))
    assert r.returncode == 0, r.stderr
    cfg = dict(line.split(" = ") for line in r.stdout.splitlines() if " = " in line and not line.startswith("#"))
    assert float(cfg["row-period-us"]) == pytest.approx(20.0, rel=0.01)
    assert float(cfg["exposure-us"]) == pytest.approx(312.0, rel=0.05)


def test_probe_live_through_the_picamera2_standin(tmp_path, monkeypatch, capsys):
    """``occ-rx probe --camera picamera2``: frames from the picamera2 STAND-IN (its buffers hold a square
    wave seen by the receiver's physics, 1920x1080), measured like a capture."""
    from receiver.io.cameras import picamera2_standin as standin
    from receiver.io.capture import open_capture
    from receiver.tools import probe

    cap = open_capture(square_wave_capture(tmp_path / "sq", hz=1000.0, ts_us=18.904, exposure_us=300.0))
    small = [cap.read_frame(i).image for i in range(len(cap))]

    def feed(cam, name, k):
        w, h = cam.camera_config[name]["size"]
        full = np.zeros((h, w, 3), np.uint8)
        full[:, 900:964] = small[k % len(small)][..., None]  # the LED's columns in a 1920-wide frame
        return standin.rgb_buffer(full, cam.camera_config[name]["format"])

    monkeypatch.setitem(sys.modules, "picamera2", standin)
    monkeypatch.setattr(standin, "feed", feed)
    monkeypatch.setattr(standin, "distinct_frames", len(small))
    code = probe.main(["--camera", "picamera2", "--square-hz", "1000", "--exposure-us", "300", "--frames", "6",
                       "--preview", str(tmp_path / "p.png")])
    out = capsys.readouterr().out
    assert code == 0, out
    cfg = dict(line.split(" = ") for line in out.splitlines() if " = " in line and not line.startswith("#"))
    assert float(cfg["row-period-us"]) == pytest.approx(18.904, rel=0.002)
    assert float(cfg["exposure-us"]) == pytest.approx(300.0, rel=0.03)
    assert cv2.imread(str(tmp_path / "p.png")).shape == (1080, 1920 + 320, 3)
