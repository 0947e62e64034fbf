"""Raw Bayer frames: the packed formats, the green sites, raw captures from occ-sim and their replay."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from receiver.io import raw
from receiver.io.capture import CaptureError, open_capture
from receiver.tools.scoring import score_packets

FORMATS = ["SRGGB10_CSI2P", "SGRBG10_CSI2P", "SGBRG12_CSI2P", "SBGGR12_CSI2P", "SRGGB10", "SRGGB12",
           "SRGGB8", "SBGGR16"]


def test_csi2_raw10_byte_layout():
    # MIPI CSI-2 RAW10: 8 high bits of 4 pixels, then their 2 low bits, pixel 0 lowest
    px = np.array([[0x3FF, 0x001, 0x2AA, 0x155]], np.uint16)
    b = raw.pack(px, "SRGGB10_CSI2P")
    assert b.tolist() == [[0xFF, 0x00, 0xAA, 0x55, 0b01_10_01_11]]
    assert raw.unpack(b, "SRGGB10_CSI2P", 4).tolist() == px.tolist()


def test_csi2_raw12_byte_layout():
    px = np.array([[0xABC, 0x123]], np.uint16)
    b = raw.pack(px, "SRGGB12_CSI2P")
    assert b.tolist() == [[0xAB, 0x12, 0x3C]]  # pixel 0's low nibble in bits 0-3, pixel 1's in 4-7
    assert raw.unpack(b, "SRGGB12_CSI2P", 2).tolist() == px.tolist()


@pytest.mark.parametrize("name", FORMATS)
def test_pack_unpack_and_green_sites(name):
    fmt = raw.parse_format(name)
    rng = np.random.default_rng(3)
    px = rng.integers(0, fmt.full_scale + 1, (10, 48)).astype(np.uint16)
    buf = raw.pack(px, fmt, stride=fmt.row_bytes(48) + 16)  # padded rows, as the ISP pads
    assert buf.shape == (10, fmt.row_bytes(48) + 16)
    assert np.array_equal(raw.unpack(buf, fmt, 48), px)
    green = raw.green_plane(buf, fmt, 48)
    # the green sites by hand: RGGB/BGGR have green at odd columns of even rows, even columns of odd rows
    first = 1 if fmt.order in ("RGGB", "BGGR") else 0
    assert np.array_equal(green[0], px[0, first::2]) and np.array_equal(green[1], px[1, 1 - first::2])
    plane = raw.GreenPlane(buf, fmt, 48)
    assert plane.shape == (10, 24) and plane.dtype == np.uint16
    for cols in (slice(5, 13), slice(0, 24), slice(0, 24, 4), slice(23, 24)):
        assert np.array_equal(plane[:, cols], green[:, cols]), cols
    assert np.array_equal(np.asarray(plane), green)


def test_unknown_raw_formats_are_one_line_errors():
    for bad, hint in (("SRGGB14_CSI2P", "unpacks"), ("RGGB_PISP_COMP1", "SRGGB16"), ("YUV420", "unpacks"),
                      (None, "a name")):
        with pytest.raises(raw.RawFormatError, match=hint) as e:
            raw.parse_format(bad)
        assert "\n" not in str(e.value)
    with pytest.raises(raw.RawFormatError, match="too short"):
        raw.green_plane(np.zeros((4, 10), np.uint8), "SRGGB10_CSI2P", 16)


def test_black_level_from_libcamera_metadata():
    fmt = raw.parse_format("SRGGB10_CSI2P")
    # libcamera: 16-bit scale, order R, Gr, Gb, B
    assert raw.black_level_from_metadata({"SensorBlackLevels": (4096, 4160, 4032, 4096)}, fmt) == 64.0
    assert raw.black_level_from_metadata({}, fmt) == 0.0
    assert raw.black_level_from_metadata({"SensorBlackLevels": (256,) * 4}, raw.parse_format("SRGGB12")) == 16.0


def _sim(tmp_path, *args):
    out = tmp_path / "cap"
    r = subprocess.run([sys.executable, "-m", "receiver.tools.simulate", str(out), "-q", *args],
                       capture_output=True, text=True, timeout=300)
    return out, r


@pytest.mark.parametrize("fmt", ["SRGGB10_CSI2P", "SGBRG12_CSI2P"])
def test_raw_bayer_replay_decodes(tmp_path, fmt):
    out, r = _sim(tmp_path, "-n", "16", "--keep-columns", "64", "--snr-db", "20", "--raw-format", fmt,
                  "--source-rows", "0.03", "0.97", "--seed", "5")
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "capture.json").read_text())
    assert meta["raw_format"] == fmt and meta["gamma"] == 1.0 and meta["black_level"] == 64
    assert meta["bit_depth"] == int(fmt[5:7])
    buf = np.load(out / "frame_000000.npy")
    assert buf.dtype == np.uint8 and buf.shape == (1080, raw.parse_format(fmt).row_bytes(64))  # packed rows
    cap = open_capture(out)
    assert cap.scene.width == 32 and cap.scene.channel == "gray"  # the green sites: half the columns
    frame = cap.read_frame(0)
    assert isinstance(frame.image, raw.GreenPlane)
    assert int(np.asarray(frame.image).min()) >= 64 - 20  # the black level is in the data (read noise aside)
    run = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(out)],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    decoded = [json.loads(x) for x in run.stdout.splitlines() if x.strip()]
    truth = json.loads((out / "truth.json").read_text())["packets"]
    s = score_packets(truth, decoded)
    assert s.packets >= 8 and s.bits == 42 * s.packets  # 16 frames: at least 336 data bits
    assert s.errors == 0 and s.false_packets == 0, s  # 0 errors in s.bits bits at 20 dB


def test_raw_capture_with_a_bad_format_or_frame_is_a_clear_error(tmp_path):
    out, r = _sim(tmp_path, "-n", "2", "--keep-columns", "64", "--raw-format", "SRGGB14_CSI2P")
    assert r.returncode == 2 and "unknown raw format 'SRGGB14_CSI2P'" in r.stderr
    assert "Traceback" not in r.stderr
    out, r = _sim(tmp_path, "-n", "2", "--keep-columns", "64", "--raw-format", "SRGGB10_CSI2P")
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "capture.json").read_text())
    meta["raw_format"] = "BGGR_PISP_COMP1"
    (out / "capture.json").write_text(json.dumps(meta))
    with pytest.raises(CaptureError, match="unknown raw format 'BGGR_PISP_COMP1'.*SRGGB16"):
        open_capture(out)
    run = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "unknown raw format" in run.stderr and "Traceback" not in run.stderr
    meta["raw_format"] = "SRGGB10_CSI2P"
    (out / "capture.json").write_text(json.dumps(meta))
    np.save(out / "frame_000001.npy", np.zeros((1080, 10), np.uint8))  # rows too short
    with pytest.raises(CaptureError, match="frame_000001.npy.*too short"):
        open_capture(out).read_frame(1)


def test_isp_default_frames_are_written_and_decode(tmp_path):
    out, r = _sim(tmp_path, "-n", "12", "--keep-columns", "64", "--isp", "default", "--source-rows", "0.03", "0.97")
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "capture.json").read_text())
    assert meta["gamma"] == "srgb" and meta["channel"] == "gray" and "default" in meta["isp"]
    run = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(out)],
                         capture_output=True, text=True, timeout=300)
    decoded = [json.loads(x) for x in run.stdout.splitlines() if x.strip()]
    s = score_packets(json.loads((out / "truth.json").read_text())["packets"], decoded)
    assert s.packets >= 5 and s.false_packets == 0 and s.decoded >= s.packets - 1, s  # at 20 dB, of >= 210 bits
