"""Another colour plane where the configured one clips (receiver/frontend/planes.py): the choice itself, the
other camera model's over-exposed source decoded from its red plane, the way back, and the colour orders the
camera backends hand over."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from receiver.frontend.planes import PlaneChoice, PlaneConfig, PlaneReading, clipped_rows, plane_index
from receiver.frontend.preprocess import PreprocessConfig, Preprocessor, select_plane
from receiver.io.capture import open_capture
from receiver.pipeline import FrameDecoder
from receiver.types import Frame, SceneInfo
from tests.receiver.other_camera_support import decode_other_camera


def _look(red: float, green: float, blue: float, light=(0.3, 0.6, 0.3)) -> PlaneReading:
    return PlaneReading({"red": red, "green": green, "blue": blue}, dict(zip(("red", "green", "blue"), light)))


def test_the_choice():
    """The shares are of the source's rows that clip (half their columns at full scale)."""
    c = PlaneChoice("green")
    assert c.choose(_look(0.0, 0.015, 0.0)) is None and c.current == "green"  # under 2 %: kept
    assert c.choose(_look(0.0, 0.4, 0.004, light=(0.3, 0.9, 0.35))) == "blue"  # the brightest that does not clip
    assert c.choose(_look(0.0, 0.4, 0.004)) is None and c.current == "blue"  # where it is
    assert c.choose(_look(0.0, 0.0009, 0.0)) == "green"  # green under 0.1 %: back to the configured plane
    c = PlaneChoice("green")
    assert c.choose(_look(0.55, 0.66, 0.6)) is None  # every plane clips, none clearly less (0.55 > 0.8 x 0.66)
    assert c.choose(_look(0.41, 0.66, 0.51)) == "red"  # the one that clips least
    assert c.choose(_look(0.41, 0.6, 0.51)) is None  # and it stays while green clips
    # red no longer clips, green at 0.4 % and not twice red's light: not yet back
    assert c.choose(_look(0.004, 0.004, 0.3, light=(0.3, 0.5, 0.3))) is None
    assert c.choose(_look(0.3, 0.004, 0.3)) == "green"  # red clipping again: the brightest that does not
    red_only = PlaneChoice("red")
    assert red_only.choose(_look(0.03, 0.0, 0.0, light=(0.9, 0.5, 0.2))) == "green"  # a configured red, too
    assert red_only.choose(_look(0.03, 0.006, 0.006)) is None  # none under 0.5 %, none clipping clearly less


def test_a_plane_with_far_more_light():
    """A coloured LED: a plane that does not clip and has twice the light of the one in use is taken; back to the
    configured plane once that one is no longer half as bright as the brightest.  A white LED stays on green."""
    assert PlaneChoice("green").choose(_look(0.0, 0.0, 0.0, light=(0.55, 1.0, 0.7))) is None
    c = PlaneChoice("green")
    assert c.choose(_look(0.0, 0.0, 0.0, light=(0.9, 0.15, 0.05))) == "red" and c.reason == "light"
    assert c.choose(_look(0.0, 0.0, 0.0, light=(0.9, 0.15, 0.05))) is None
    assert c.choose(_look(0.0, 0.0, 0.0, light=(0.9, 0.4, 0.05))) is None  # green under half of red: stays
    assert c.choose(_look(0.0, 0.0, 0.0, light=(0.5, 0.3, 0.1))) == "green" and c.reason == "back"
    c = PlaneChoice("green")
    assert c.choose(_look(0.3, 0.0, 0.0, light=(0.99, 0.15, 0.05))) is None  # the bright plane clips: no move


def test_clipped_rows():
    px = np.zeros((100, 16), np.float32)
    px[:10, :8] = 1.0  # ten rows half clipped
    px[10:20, :7] = 1.0  # ten with 7 of 16 columns
    px[50:, 3] = 1.0  # one column everywhere (a hot column, scattered pixels)
    assert clipped_rows(px, 0.995, share=0.5) == 0.10  # mlse's censored rows: half the columns at full scale
    # the plane choice counts only rows three quarters at full scale: noise at 0-2 dB puts half the columns of a
    # bright source's rows there, an over-exposed LED clips whole rows
    assert clipped_rows(px, 0.995) == 0.0
    px[30:35, :12] = 1.0
    assert clipped_rows(px, 0.995) == 0.05 and clipped_rows(px, 0.995, share=0.5) == 0.15
    assert clipped_rows(px[:0], 0.995) == 0.0


def test_when_the_planes_are_looked_at():
    c = PlaneChoice("green", PlaneConfig(every=5, back_every=30))

    def frames(n, saturated, look):
        seen = []
        for k in range(n):
            if c.due(saturated):
                seen.append(k)
                c.choose(look)
        return seen

    assert frames(40, 0.005, _look(0.0, 0.005, 0.0)) == [0, 30]  # not clipping: the first frame, then every 30
    assert frames(20, 0.2, _look(0.3, 0.2, 0.3)) == [0, 5, 10, 15]  # clipping: at once, then every 5th frame
    assert frames(1, 0.2, _look(0.0, 0.2, 0.0)) == [0]  # 5 frames after the last look
    assert c.current == "red"
    assert frames(61, 0.0, _look(0.0, 0.1, 0.0)) == [29, 59]  # on another plane: every 30 frames
    assert not PlaneChoice("gray").active(np.zeros((4, 4, 3), np.uint8))  # the planes' mean: no single plane
    assert not PlaneChoice("green").active(np.zeros((4, 4), np.uint8))  # one plane: nothing to move to
    assert not PlaneChoice("green", PlaneConfig(enabled=False)).active(np.zeros((4, 4, 3), np.uint8))
    assert PlaneChoice("green").active(np.zeros((4, 4, 4), np.uint8))


def test_plane_orders():
    img = np.stack([np.full((2, 3), v, np.uint8) for v in (10, 20, 30, 40)], axis=2)
    assert plane_index("RGBX", "blue") == 2 and plane_index("BGRX", "blue") == 0 and plane_index("BGR", "red") == 2
    assert select_plane(img, "red", "BGRX")[0, 0] == 30 and select_plane(img, "green", "BGRX")[0, 0] == 20
    assert select_plane(img[..., :3], "gray", "BGR")[0, 0] == 20
    f = Frame(image=img, index=0, colours="BGRX")
    assert f.rgb()[0, 0].tolist() == [30, 20, 10]
    with pytest.raises(ValueError, match="hold no blue plane"):
        select_plane(img, "blue", "RGXX")


def _other_camera(tmp_path, peak: float, **kw):
    return decode_other_camera(tmp_path, "imx219-1080p", 760.0, 72, 40, peak=peak, **kw)


def test_an_over_exposed_source_is_read_from_a_plane_that_does_not_clip(tmp_path, caplog):
    """The other camera model, IMX219 760 us (ESR 8.0), the LED's brightest pixel at 3 times full scale: green at
    full scale in 96 % of the source's rows, red in 15 %.  On green nothing of 89 packets can be read (1,602 bits);
    from the red plane all of them are."""
    with caplog.at_level(logging.INFO, logger="occ-rx.pipeline"):
        s, _, _ = _other_camera(tmp_path / "default", 3.0)
    assert "the green plane clips over the source" in caplog.text and "decoding the red plane instead" in caplog.text
    kept, _, _ = _other_camera(tmp_path / "kept", 3.0, decoder=lambda scene: FrameDecoder(
        scene, equalizer="auto", calibrate_every=30, preprocess_config=PreprocessConfig(planes=PlaneConfig(enabled=False))))
    assert s.bits == kept.bits >= 1_600
    # green, clipped in 96 % of its rows: nothing to read there (mlse says so: before the clipped rows were lower
    # bounds, it published 6 false packets)
    assert kept.decoded <= 5 and kept.false_packets == 0 and kept.packet_errors == 0
    assert s.missed == 0 and s.errors == 0 and s.false_packets == 0 and s.packet_errors == 0


def test_back_to_the_configured_plane_once_it_no_longer_clips(tmp_path, caplog):
    """40 over-exposed frames, then 40 of the same scene within full scale: the red plane for the first, green
    again for the second (both decoded, 0 errors)."""
    _other_camera(tmp_path / "bright", 3.0)
    _other_camera(tmp_path / "fine", 0.8)
    frames = list(open_capture(tmp_path / "bright")) + [
        Frame(image=f.image, index=40 + f.index, timestamp_ns=f.timestamp_ns) for f in open_capture(tmp_path / "fine")]
    dec = FrameDecoder(open_capture(tmp_path / "bright").scene, equalizer="auto", calibrate_every=30)
    planes, found = [], 0
    with caplog.at_level(logging.INFO, logger="occ-rx.pipeline"):
        for f in frames:
            res = dec.decode(f)
            planes.append(dec.preprocessor.planes.current)
            found += len(res.packets)
    assert planes[10:40] == ["red"] * 30 and planes[-1] == "green"
    back = planes.index("green", 40)
    assert back <= 40 + 31  # within one look at the configured plane (every 30 frames)
    assert "the green plane no longer clips over the source: decoding it again" in caplog.text
    assert found >= 2 * 89 - 10


def test_a_clean_source_stays_on_the_configured_plane(tmp_path):
    s, _, res = _other_camera(tmp_path, 0.8)
    assert s.missed == 0 and s.errors == 0


def test_bgr_frames_decode_as_their_rgb_capture(tmp_path):
    """A camera backend's B, G, R frame (V4L2's; ``Frame.colours``) gives the preprocessor the same ROI as the
    capture's R, G, B frame, on the plane it moved to as well."""
    _other_camera(tmp_path, 3.0)
    cap = open_capture(tmp_path)
    rgb, bgr = Preprocessor(cap.scene), Preprocessor(cap.scene)
    for f in list(cap)[:12]:
        a = rgb.process(f)
        b = bgr.process(Frame(image=np.ascontiguousarray(f.image[..., ::-1]), index=f.index, colours="BGR"))
        assert a.plane == b.plane and np.array_equal(a.roi.pixels, b.roi.pixels)
    assert rgb.planes.current == "red"


def test_a_recorded_bgr_frame_replays_as_rgb(tmp_path):
    from receiver.service.ratelimit import WarningLimiter
    from receiver.service.recording import Recorder
    from receiver.service.stats import Stats

    img = np.zeros((8, 20, 3), np.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 30, 20, 10  # B, G, R
    rec = Recorder(tmp_path / "rec", 0, "png", Stats(), WarningLimiter(logging.getLogger("test")))
    rec.write(Frame(image=img, index=0, colours="BGR"), SceneInfo(width=20, height=8))
    rec.writer.close()
    back = open_capture(tmp_path / "rec").read_frame(0).image
    assert back[0, 0].tolist() == [10, 20, 30]  # R, G, B


def test_where_every_plane_clips_mlse_reads_the_clipped_rows_as_lower_bounds(tmp_path, caplog):
    """IMX219 380 us (ESR 4.0), the LED at 3 times full scale: the red plane it moves to still clips in about a
    third of the source's rows.  ``auto`` then runs mlse, whose clipped rows are lower bounds on their light
    (receiver/equalizers/mlse.py, censored_metrics): all 88 packets, 0 errors in 1,584 bits (with the clipped
    rows read as linear, one packet was lost)."""
    with caplog.at_level(logging.INFO, logger="occ-rx.pipeline"):
        s, _, _ = decode_other_camera(tmp_path, "imx219-1080p", 380.0, 66, 40, peak=3.0)
    assert "decoding the red plane instead" in caplog.text
    assert "the source clips in" in caplog.text and "mlse, the one equalizer that models a clipped row" in caplog.text
    assert s.bits >= 1_580 and s.missed == 0 and s.errors == 0 and s.false_packets == 0


def test_a_monochrome_sensor_clipped_flat_publishes_nothing(tmp_path, caplog):
    """A monochrome sensor (no other plane), the LED at 3 times full scale, IMX219 760 us: 97-100 % of the
    source's rows at full scale.  Nothing can be read there; with the clipped rows read as linear mlse published
    10 packets in 40 frames, 9 of them false.  Now none, and the log says why."""
    with caplog.at_level(logging.INFO):
        s, _, res = decode_other_camera(tmp_path, "imx219-1080p", 760.0, 72, 40, peak=3.0, mosaic=False)
    assert s.decoded == 0 and s.false_packets == 0 and s.packet_errors == 0
    assert "too few unclipped rows to detect anything" in " ".join(res.warnings)
    assert "the source clips in" in caplog.text


def test_a_monochrome_sensor_clipped_at_a_short_exposure_decodes(tmp_path, caplog):
    """The same sensor and LED at 130 us (ESR 1.4): the rows whose window holds few lit chips stay under full
    scale.  The threshold, which the table picks within full scale, decoded 3 of 90 packets (its level comes
    from the ROI's spread, which the clipped rows squeeze); ``auto`` runs mlse, which decodes all 90 with 0
    errors in 1,620 bits."""
    with caplog.at_level(logging.INFO, logger="occ-rx.pipeline"):
        s, _, _ = decode_other_camera(tmp_path, "imx219-1080p", 130.0, 62, 40, peak=3.0, mosaic=False)
    assert "the source clips in" in caplog.text and "(within full scale: none)" in caplog.text
    assert s.bits >= 1_600 and s.missed == 0 and s.errors == 0 and s.false_packets == 0


def test_a_red_led_is_read_from_the_red_plane(tmp_path, caplog):
    """A red LED (the other camera model's sites get 1, 0.15 and 0.05 of its light), exposed for the red sites,
    12 dB, IMX219 760 us: on the green plane 30 of 89 packets were lost and 15 published with wrong bits
    (``occ-rx --replay``, 1,602 bits); from the red plane, which carries 3 times green's light over the source,
    all of them."""
    # from frame 1: the first frame is decoded before the binning starts (the daemon's start-up hold, which this
    # frame-by-frame decoder has not, bins from the first frame), and at 9.7 dB on 16 columns ESR 8 is past mlse
    red = {"led_rgb": (1.0, 0.15, 0.05), "snr_db": 12.0, "from_frame": 1}
    with caplog.at_level(logging.INFO, logger="occ-rx.pipeline"):
        s, _, _ = _other_camera(tmp_path / "default", 0.8, **red)
    assert "the red plane carries most of the source's light" in caplog.text
    kept, _, _ = _other_camera(tmp_path / "kept", 0.8, decoder=lambda scene: FrameDecoder(
        scene, equalizer="auto", calibrate_every=30, preprocess_config=PreprocessConfig(planes=PlaneConfig(enabled=False))),
        **red)
    assert s.bits == kept.bits >= 1_560
    assert kept.missed >= 10 and kept.packet_errors + kept.false_packets >= 5
    assert s.missed == 0 and s.errors == 0 and s.false_packets == 0 and s.packet_errors == 0


def test_noise_at_full_scale_at_0_db_keeps_the_configured_plane():
    # occ-sim's table cell at 85 us (ESR 0.9), IMX219, 0 dB: noise puts half the columns of more than 2 % of the
    # rows at full scale. The plane choice counts whole rows only (planes.PLANE_SHARE): with half the columns as
    # its rule the receiver moved to a dimmer plane and mlse lost 541 of 1,620 data bits; 0 on green
    from receiver.phy.sensors import SENSORS
    from receiver.tools import grid

    pt = grid.Point(85.0, SENSORS["imx219-1080p"].row_period_us, "imx219-1080p")
    cell = grid.measure(grid.FrameStore(pt, 1600), 0.0, "mlse")
    assert cell["bits"] >= 1600
    assert cell["errors"] == 0 and cell["missed"] == 0 and cell["false_packets"] == 0, cell
