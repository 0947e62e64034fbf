"""Capture directories: a written capture reads back identically; each malformed input gets its
own clear error naming the file and the problem."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from receiver.io.capture import (CaptureError, CaptureWriter, load_frame_file, open_capture,
                              read_capture_json, read_truth, write_truth)
from receiver.phy.link import LinkParams
from receiver.types import Frame, SceneInfo

H, W = 24, 40


def _frames(dtype, colour: bool, n: int = 3, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    shape = (H, W, 3) if colour else (H, W)
    if dtype == np.float32:
        return [rng.random(shape, dtype=np.float32) for _ in range(n)]
    top = np.iinfo(dtype).max
    out = [rng.integers(0, top + 1, shape, dtype=dtype) for _ in range(n)]
    out[0].flat[:2] = (0, top)  # the extremes survive the trip
    return out


def _write(tmp: Path, frames, fmt="png", bit_depth=8, channel="green", **extra) -> Path:
    scene = SceneInfo(link=LinkParams(exposure_us=300.0), width=W, height=H, fps=25.0,
                      bit_depth=bit_depth, channel=channel, crop_x=5, crop_y=7)
    with CaptureWriter(tmp, scene, fmt=fmt, extra=extra) as w:
        for i, img in enumerate(frames):
            w.write(Frame(image=img, index=i, timestamp_ns=1000 + 40_000_000 * i))
    return tmp


CASES = [
    ("png", np.uint8, False, 8), ("png", np.uint8, True, 8),
    ("png", np.uint16, False, 16), ("png", np.uint16, True, 16),
    ("npy", np.uint8, False, 8), ("npy", np.uint16, True, 12),
    ("npy", np.float32, False, 8), ("npy", np.float32, True, 16),
]


@pytest.mark.parametrize("fmt,dtype,colour,bit_depth", CASES)
def test_round_trip(tmp_path, fmt, dtype, colour, bit_depth):
    frames = _frames(dtype, colour)
    _write(tmp_path, frames, fmt=fmt, bit_depth=bit_depth, channel="red" if colour else "gray",
           operator="bench 3")
    cap = open_capture(tmp_path)
    assert len(cap) == len(frames)
    assert cap.scene.width == W and cap.scene.height == H and cap.scene.bit_depth == bit_depth
    assert (cap.scene.crop_x, cap.scene.crop_y, cap.scene.fps) == (5, 7, 25.0)
    assert cap.scene.link.exposure_us == 300.0
    assert cap.raw["operator"] == "bench 3"  # extra keys are written, and ignored by the scene
    got = list(cap)
    for i, (f, ref) in enumerate(zip(got, frames)):
        assert isinstance(f, Frame)
        assert f.image.dtype == ref.dtype and f.image.shape == ref.shape
        np.testing.assert_array_equal(f.image, ref)
        assert f.timestamp_ns == 1000 + 40_000_000 * i
        assert f.exposure_us == 300.0 and f.index == i


def test_png_colour_is_rgb_on_disk_order(tmp_path):
    """A pure red frame written by us is red for any other PNG reader (cv2 stores BGR)."""
    import cv2

    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 200
    _write(tmp_path, [img], channel="red")
    bgr = cv2.imread(str(tmp_path / "frame_000000.png"), cv2.IMREAD_UNCHANGED)
    assert bgr[0, 0].tolist() == [0, 0, 200]
    assert load_frame_file(tmp_path / "frame_000000.png")[0, 0].tolist() == [200, 0, 0]


def test_frames_default_to_name_order_and_timestamps_to_fps(tmp_path):
    frames = _frames(np.uint8, False, n=3)
    _write(tmp_path, frames)
    d = json.loads((tmp_path / "capture.json").read_text())
    del d["frames"], d["timestamps_ns"]
    (tmp_path / "capture.json").write_text(json.dumps(d))
    (tmp_path / "frame_000001.png").rename(tmp_path / "a_first.png")
    cap = open_capture(tmp_path)
    assert cap.frame_names == ["a_first.png", "frame_000000.png", "frame_000002.png"]
    assert [f.timestamp_ns for f in cap] == [0, 40_000_000, 80_000_000]
    np.testing.assert_array_equal(cap.read_frame(0).image, frames[1])


def test_minimal_capture_json_uses_documented_defaults(tmp_path):
    (tmp_path / "capture.json").write_text(json.dumps(
        {"width": W, "height": H, "row_period_us": 18.904, "exposure_us": 444, "symbol_us": 94.5}))
    scene, raw = read_capture_json(tmp_path)
    assert (scene.fps, scene.gamma, scene.bit_depth, scene.channel) == (30.0, "srgb", 8, "green")
    assert scene.framing.header == "11111" and scene.framing.data_bits == 42


def test_truth_round_trip_and_validation(tmp_path):
    truth = {"framing": {"header": "11111", "data_bits": 4, "stuff_every": 3, "trailer": "0"},
             "packets": [{"frame": 0, "row": 143.6, "data_bits": "0100"}]}
    assert read_truth(tmp_path) is None
    write_truth(tmp_path, truth)
    assert read_truth(tmp_path) == truth
    (tmp_path / "truth.json").write_text(json.dumps({"packets": [{"frame": 0, "row": 1.0, "data_bits": "01x"}]}))
    with pytest.raises(CaptureError, match=r"truth\.json: packet 0: 'data_bits'"):
        read_truth(tmp_path)


# ----------------------------------------------------------------------------- malformed input
@pytest.fixture
def good(tmp_path) -> Path:
    return _write(tmp_path, _frames(np.uint8, False, n=3))


def _edit_json(d: Path, **changes) -> None:
    p = d / "capture.json"
    j = json.loads(p.read_text())
    for k, v in changes.items():
        if v is _DEL:
            del j[k]
        else:
            j[k] = v
    p.write_text(json.dumps(j))


_DEL = object()


def test_missing_capture_json(tmp_path):
    with pytest.raises(CaptureError, match=r"capture\.json: missing capture\.json"):
        open_capture(tmp_path)


def test_missing_directory(tmp_path):
    with pytest.raises(CaptureError, match=r"nowhere: capture directory not found"):
        open_capture(tmp_path / "nowhere")


def test_invalid_json(good):
    (good / "capture.json").write_text('{"width": 40,')
    with pytest.raises(CaptureError, match=r"capture\.json: invalid JSON"):
        open_capture(good)


@pytest.mark.parametrize("key", ["width", "height", "row_period_us", "exposure_us", "symbol_us"])
def test_missing_required_key(good, key):
    _edit_json(good, **{key: _DEL})
    with pytest.raises(CaptureError, match=rf"capture\.json: missing required key '{key}'"):
        open_capture(good)


@pytest.mark.parametrize("changes,message", [
    ({"width": "wide"}, r"'width' must be an integer, got 'wide'"),
    ({"height": 0}, r"'height' must be at least 1"),
    ({"exposure_us": -5.0}, r"'exposure_us' must be positive, got -5.0"),
    ({"row_period_us": True}, r"'row_period_us' must be a number"),
    ({"symbol_us": 1.0}, r"invalid link parameters: symbol_us=1.0 is shorter"),
    ({"fps": 0}, r"'fps' must be positive"),
    ({"gamma": "log"}, r"gamma must be 'srgb', 'linear' or a positive number, got 'log'"),
    ({"gamma": -2.2}, r"gamma must be 'srgb', 'linear' or a positive number, got -2.2"),
    ({"channel": "purple"}, r"unknown channel 'purple'"),
    ({"bit_depth": 24}, r"'bit_depth' must be between 1 and 16"),
    ({"crop_y": -1}, r"'crop_y' must be at least 0"),
    ({"black_level": -3}, r"'black_level' must not be negative"),
    ({"format": "occ-capture/2"}, r"unsupported format 'occ-capture/2'"),
    ({"framing": {"header": "12"}}, r"invalid 'framing': header must be a string of 0 and 1"),
    ({"frames": "frame_000000.png"}, r"'frames' must be a list of file names"),
    ({"frames": ["../elsewhere.png"]}, r"frame name '\.\./elsewhere\.png' must be relative to the capture directory"),
    ({"frames": ["frame.jpg"]}, r"frame 'frame\.jpg' is neither \.png nor \.npy"),
    ({"timestamps_ns": [0, 1]}, r"wrong number of timestamps: 2 'timestamps_ns' for 3 frames"),
    ({"timestamps_ns": [0, 1, 2.5]}, r"'timestamps_ns' must be a list of integers"),
])
def test_bad_capture_json_values(good, changes, message):
    _edit_json(good, **changes)
    with pytest.raises(CaptureError, match=r"capture\.json: " + message):
        open_capture(good)


def test_unknown_keys_are_ignored(good):
    _edit_json(good, lens="50mm", notes={"a": 1})
    assert len(list(open_capture(good))) == 3


def test_frame_listed_but_missing_is_reported_and_skipped(good):
    (good / "frame_000001.png").unlink()
    items = list(open_capture(good))
    assert [type(x) for x in items] == [Frame, CaptureError, Frame]
    assert str(items[1]) == f"{good / 'frame_000001.png'}: frame listed in capture.json but missing"
    assert items[2].index == 2  # the frames after the bad one are still delivered


def test_truncated_png(good):
    p = good / "frame_000001.png"
    p.write_bytes(p.read_bytes()[:-40])
    items = list(open_capture(good))
    assert isinstance(items[1], CaptureError) and isinstance(items[2], Frame)
    assert str(items[1]).startswith(str(p)) and "truncated PNG" in str(items[1])


def test_corrupt_png_data(good):
    p = good / "frame_000001.png"
    data = bytearray(p.read_bytes())
    data[40:120] = bytes(80)  # destroys the IHDR/IDAT data but keeps IEND
    p.write_bytes(bytes(data))
    with pytest.raises(CaptureError, match=r"frame_000001\.png: unreadable PNG"):
        open_capture(good).read_frame(1)


def test_not_a_png(good):
    (good / "frame_000002.png").write_text("hello")
    with pytest.raises(CaptureError, match=r"frame_000002\.png: not a PNG file"):
        open_capture(good).read_frame(2)


def test_wrong_size(good):
    _edit_json(good, width=W + 1)
    with pytest.raises(CaptureError, match=rf"frame_000000\.png: wrong size {W}x{H}: capture\.json says "
                                           rf"width={W + 1}, height={H}"):
        open_capture(good).read_frame(0)


def test_wrong_dtype_for_bit_depth(good):
    _edit_json(good, bit_depth=16)
    with pytest.raises(CaptureError, match=r"frame_000000\.png: wrong dtype uint8 for bit_depth=16"):
        open_capture(good).read_frame(0)


@pytest.mark.parametrize("array,message", [
    (np.zeros((H, W), np.float64), r"wrong dtype float64"),
    (np.zeros((H, W), np.int32), r"wrong dtype int32"),
    (np.zeros((H, W, 4), np.uint8), r"wrong frame shape \(24, 40, 4\)"),
    (np.zeros((H,), np.uint8), r"wrong frame shape \(24,\)"),
])
def test_bad_npy_frames(good, array, message):
    np.save(good / "odd.npy", array)
    _edit_json(good, frames=["odd.npy"], timestamps_ns=_DEL)
    with pytest.raises(CaptureError, match=r"odd\.npy: " + message):
        open_capture(good).read_frame(0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_or_inf_in_float_frame(good, bad):
    img = np.full((H, W), 0.5, np.float32)
    img[3, 4] = bad
    img[5, 6] = bad
    np.save(good / "f.npy", img)
    _edit_json(good, frames=["f.npy"], timestamps_ns=_DEL)
    with pytest.raises(CaptureError, match=r"f\.npy: float frame holds 2 NaN or inf value\(s\)"):
        open_capture(good).read_frame(0)


def test_truncated_npy(good):
    np.save(good / "t.npy", np.zeros((H, W), np.uint8))
    raw = (good / "t.npy").read_bytes()
    (good / "t.npy").write_bytes(raw[: len(raw) // 2])
    _edit_json(good, frames=["t.npy"], timestamps_ns=_DEL)
    with pytest.raises(CaptureError, match=r"t\.npy: unreadable or truncated NPY"):
        open_capture(good).read_frame(0)


def test_writer_refuses_inconsistent_frames(tmp_path):
    scene = SceneInfo(width=W, height=H, bit_depth=8)
    w = CaptureWriter(tmp_path, scene, fmt="png")
    with pytest.raises(CaptureError, match=r"wrong size 41x24"):
        w.write(np.zeros((H, W + 1), np.uint8))
    with pytest.raises(CaptureError, match=r"PNG frames must be uint8 or uint16, got float32"):
        w.write(np.zeros((H, W), np.float32))
    with pytest.raises(CaptureError, match=r"wrong dtype uint16 for bit_depth=8"):
        w.write(np.zeros((H, W), np.uint16))
