"""The camera table (receiver/phy/sensors.py) and its wiring: --camera-model, capture.json's
camera_model key, occ-sim --camera-model."""

from __future__ import annotations

import contextlib
import io
import json
import re

import pytest

from receiver.io.capture import CaptureError, read_capture_json
from receiver.phy.sensors import SENSORS, SensorError, SensorMode, lookup
from receiver.service.cli import main
from receiver.service.config import ConfigError, link_from, load_settings
from receiver.service.daemon import live_scene
from receiver.phy.link import LinkParams
from receiver.tools import simulate


def test_every_entry_names_its_source_and_its_numbers_follow_from_it():
    assert len(SENSORS) >= 12
    for name, m in SENSORS.items():
        assert name == m.name == m.name.lower()
        assert len(m.source) > 40, name
        # each driver-derived entry states "line length N pixels / pixel rate R MHz = T us": recompute T
        hit = re.search(r"line length (\d+) pixels / pixel rate ([\d.]+) MHz = ([\d.]+) us", m.source)
        if hit is None:
            assert "estimated" in m.source, f"{name}: neither a driver formula nor 'estimated'"
            continue
        ts = int(hit.group(1)) / float(hit.group(2))
        assert abs(ts - float(hit.group(3))) < 1e-3, name
        scale = re.search(r"x ([\d.]+) sensor rows per output row", m.source)
        assert m.row_period_us == pytest.approx(ts * (float(scale.group(1)) if scale else 1.0), rel=1e-6), name


def test_known_driver_values():
    """A few figures checked by hand against the drivers (see docs/cameras.md)."""
    assert lookup("imx219-1080p").row_period_us == pytest.approx(18.904, abs=1e-3)  # the paper's Ts
    assert lookup("imx477-2028x1080").row_period_us == pytest.approx(15.1667, abs=1e-4)  # 12740 / 840 MHz
    assert lookup("imx708-2304x1296").row_period_us == pytest.approx(13.3607, abs=1e-4)  # 7824 / 585.6 MHz
    assert lookup("imx708-1080p").row_period_us == pytest.approx(13.3607 * 1.2, abs=1e-3)  # rescaled 1296 -> 1080
    assert lookup("imx708-1080p").exposure_step_us == pytest.approx(2 * 13.3607, abs=1e-3)  # 2-line steps
    assert lookup("uvc-1080p30").exposure_step_us == 100.0


def test_exposure_quantisation():
    uvc = lookup("uvc-1080p30")
    assert uvc.quantize_exposure(444.0) == 400.0 and uvc.quantize_exposure(20.0) == 100.0
    imx = lookup("IMX219-1080p ")  # case and spaces forgiven
    assert imx.quantize_exposure(444.0) == pytest.approx(23 * imx.exposure_step_us)


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(SensorError) as e:
        lookup("imx999")
    msg = str(e.value)
    assert "imx999" in msg and all(n in msg for n in SENSORS) and "\n" not in msg
    with pytest.raises(SensorError, match="row_period_us must be a positive number"):
        SensorMode("x", "X", "x", 1, 1, float("nan"), 1.0, "estimated")


def test_camera_model_option_sets_the_row_period_and_row_period_us_overrides():
    s, _ = load_settings({"camera_model": "imx708-1080p"}, None, env={})
    assert link_from(s, LinkParams()).row_period_us == pytest.approx(lookup("imx708-1080p").row_period_us)
    s, _ = load_settings({"camera_model": "imx708-1080p", "row_period_us": 14.0}, None, env={})
    assert link_from(s, LinkParams()).row_period_us == 14.0
    with pytest.raises(ConfigError, match="unknown camera model 'cm3'; known: imx219-1080p"):
        load_settings({"camera_model": "cm3"}, None, env={})


def test_live_scene_expects_the_exposure_the_sensor_applies():
    s, _ = load_settings({"camera_model": "uvc-1080p30", "exposure_us": 444.0}, None, env={})
    scene = live_scene(s)
    assert scene.link.exposure_us == 400.0 and scene.camera_model == "uvc-1080p30"
    assert scene.link.row_period_us == pytest.approx(2200 / 74.25)


def test_wrong_camera_model_is_a_one_line_error_exit_2(tmp_path, capsys):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(["--replay", str(tmp_path), "--camera-model", "picam3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "unknown camera model 'picam3'; known:" in err[0]
    assert "Traceback" not in err[0]


def _capture_json(tmp_path, **keys):
    d = {"width": 64, "height": 1080, "exposure_us": 444.0, "symbol_us": 94.5, **keys}
    (tmp_path / "capture.json").write_text(json.dumps(d))
    return tmp_path


def test_capture_json_camera_model(tmp_path):
    scene, _ = read_capture_json(_capture_json(tmp_path, camera_model="imx477-2028x1080"))
    assert scene.link.row_period_us == pytest.approx(15.1667, abs=1e-4) and scene.camera_model == "imx477-2028x1080"
    scene, _ = read_capture_json(_capture_json(tmp_path, camera_model="imx477-2028x1080", row_period_us=15.0))
    assert scene.link.row_period_us == 15.0  # what was recorded wins
    with pytest.raises(CaptureError, match="unknown camera model 'hq'"):
        read_capture_json(_capture_json(tmp_path, camera_model="hq"))
    with pytest.raises(CaptureError, match="missing required key 'row_period_us'"):
        read_capture_json(_capture_json(tmp_path))


def test_occ_sim_camera_model(tmp_path, capsys):
    out = tmp_path / "cap"
    assert simulate.main([str(out), "-n", "1", "-q", "--keep-columns", "32", "--camera-model", "uvc-1080p30",
                          "--exposure-us", "444"]) == 0
    d = json.loads((out / "capture.json").read_text())
    assert d["camera_model"] == "uvc-1080p30" and d["exposure_us"] == 400.0  # UVC steps of 100 us
    assert d["row_period_us"] == pytest.approx(2200 / 74.25)
    # the full-resolution HQ mode: its 3040-row readout does not fit 30 fps, so occ-sim lowers the rate
    cfg = simulate.config_from_args(simulate.build_parser().parse_args(
        [str(out), "--camera-model", "imx477-4056x3040"]))
    assert cfg.height == 3040 and cfg.fps * 3040 * cfg.link.row_period_us <= 1e6
    with pytest.raises(SystemExit):
        simulate.main([str(tmp_path / "x"), "--camera-model", "nope"])
    assert "unknown camera model 'nope'" in capsys.readouterr().err
