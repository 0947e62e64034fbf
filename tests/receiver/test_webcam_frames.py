"""Frames as a USB webcam or an untuned camera delivers them (docs/other_camera.md, finding 18): each frame
through JPEG (MJPG, 4:2:0 chroma), or encoded with a transfer curve that is not the sRGB the capture declares.
The other camera model's captures (benchmarks/other_camera.py), decoded frame by frame by the default path
and scored against their truth; every test says how many data bits it scored."""

from __future__ import annotations

import pytest

from tests.receiver.other_camera_support import decode_other_camera


@pytest.mark.parametrize("camera, exposure_us, quality", [
    ("uvc-1080p30", 500.0, 50),  # ESR 5.3: a CAE with its second look
    ("imx219-1080p", 661.6, 75),  # ESR 7.0
])
def test_mjpg_frames_decode_without_an_error(tmp_path, camera, exposure_us, quality):
    s, _, _ = decode_other_camera(tmp_path, camera, exposure_us, 111, 20, jpeg_quality=quality)
    assert s.bits >= 700  # 18-bit packets, 20 frames: 774-1,476 data bits
    assert s.errors == 0 and s.missed == 0 and s.false_packets == 0 and s.packet_errors == 0


def test_a_steady_source_through_mjpg_publishes_nothing(tmp_path):
    """JPEG's 8 x 8 blocks spread a pixel's noise over its neighbours, the activity check's column groups
    included (4 columns apart, inside one block): a steady source still reads as one, 40 frames."""
    s, _, last = decode_other_camera(tmp_path, "uvc-1080p30", 500.0, 131, 40, from_frame=1, extinction=1.0,
                                     jpeg_quality=50)
    assert s.decoded == 0 and s.false_packets == 0
    assert last.idle


@pytest.mark.parametrize("tone", ["rec709", "pi-default"])
def test_a_transfer_curve_other_than_the_declared_srgb(tmp_path, tone):
    """A webcam's BT.709 curve, or the Raspberry Pi's default tuning curve (a capture recorded without the
    receiver's sRGB curve), declared as sRGB: the linear light read off by up to about 30 %, still 0 errors."""
    s, _, _ = decode_other_camera(tmp_path, "imx708-1080p", 668.0, 141, 20, tone=tone)
    assert s.bits >= 600
    assert s.errors == 0 and s.missed == 0 and s.false_packets == 0 and s.packet_errors == 0
