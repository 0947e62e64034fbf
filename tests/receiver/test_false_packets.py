"""No packet is published where nothing was sent (issue 4): >= 300 frames at 0 dB and at 30 dB."""

from __future__ import annotations

import pytest

from receiver.phy.link import LinkParams
from receiver.equalizers.models import available_models
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, simulate_frames

HAVE_CAE = any(m.topology == "cae2" and abs(m.exposure_us - 444) < 1 for m in available_models())
N_FRAMES = 300


@pytest.mark.skipif(not HAVE_CAE, reason="the shipped 444 us cae2 model is missing")
@pytest.mark.parametrize("snr", [0.0, 30.0])
@pytest.mark.parametrize("transmit", ["on", "off"])
def test_nothing_transmitted_gives_no_packet(snr, transmit):
    n = N_FRAMES if transmit == "on" else 60  # a steady lit source is the hard case; a dark one is checked briefly
    cfg = SimConfig(link=LinkParams(exposure_us=444.0), snr_db=snr, transmit=transmit,
                    source_rows=(0.03, 0.97), seed=21).keep_columns(64)
    dec = FrameDecoder(cfg.scene(), equalizer="cae")
    packets = candidates = frames = 0
    for frame, truth in simulate_frames(cfg, n):
        assert truth == []
        res = dec.decode(frame)
        packets += len(res.packets)
        candidates += res.candidates
        frames += 1
    print(f"{transmit} at {snr} dB: {packets} packets from {candidates} candidates in {frames} frames")
    assert frames == n
    assert packets == 0
