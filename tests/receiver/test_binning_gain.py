"""The column binning's gain read with the same frame-to-frame reader as the decisions it serves
(receiver/frontend/binning.py, ``settle_gain``; docs/other_camera.md, finding 21).

Over a strong static texture the one-frame SNR reading counts the texture as noise, and the binned mean of
8 columns keeps most of it: the gain read that way came out at 2 dB where the frame-to-frame noise fell by
8.5.  The own columns' SNR, the binned reading less that gain, then read 21.7 dB instead of 15.4, so the
binning stopped at its next decision and started again at the one after; every change restarted the static
pattern's average, and a stream's held first frames lost their primed pattern that way."""

from __future__ import annotations

import math

from receiver.frontend.binning import ColumnBinning
from tests.receiver.other_camera_support import decode_other_camera


def test_the_gain_is_settled_by_the_binned_rois_own_reading():
    b = ColumnBinning()
    b.factor, b.gain_db, b.start_own_db = 8, 1.95, 15.36  # as decide() leaves a band that just started
    b.settle_gain(23.67)
    assert abs(b.gain_db - 8.31) < 1e-9 and b.start_own_db is None
    assert abs(b.own_snr(23.67) - 15.36) < 1e-9  # not 21.7: under 16 + 3 dB, so the binning stays
    b.settle_gain(30.0)  # settled once per band: a later reading does not move it
    assert abs(b.gain_db - 8.31) < 1e-9
    late = ColumnBinning()  # the first binned reading came after the source went from 6 to 35 dB
    late.factor, late.start_own_db = 8, 6.0
    late.settle_gain(44.0)
    assert abs(late.gain_db - 10 * math.log10(8)) < 1e-9  # at most what a mean of 8 columns can bring
    unbinned = ColumnBinning()
    unbinned.start_own_db = 15.0
    unbinned.settle_gain(23.0)  # no band in use: nothing to settle
    assert unbinned.gain_db is None


def test_a_textured_source_through_mjpg_at_15_db_keeps_its_binning(tmp_path):
    """A 20 % texture through MJPG at quality 75, 15 dB, ESR 6.8 (the case of finding 21), with the daemon's
    16 held frames: before the fix the binning stopped at the end of the held frames, the primed pattern was
    dropped, and 4 of 40 packets were lost and 2 published with wrong bits; now 0 errors in 792 data bits."""
    s, _, _ = decode_other_camera(tmp_path, "imx219-1080p", 650.0, 4242, 20, snr_db=15.0, prime=16,
                                  texture=0.2, jpeg_quality=75)
    assert s.bits >= 750
    assert s.errors == 0 and s.missed == 0 and s.false_packets == 0 and s.packet_errors == 0
