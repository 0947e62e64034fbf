"""The default path decodes a scene whose declared exposure is 20 % off either way (issue 12, item 4):
the default settings (auto, --calibrate-every 30) measure the true exposure from the first frames."""

from __future__ import annotations

import logging

import pytest

from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams
from receiver.service.config import load_settings
from receiver.service.stages import default_decoder_factory
from receiver.tools.scoring import score_packets
from receiver.tools.simulate import SimConfig, simulate_frames


@pytest.mark.parametrize("true_us, factor", [(444.0, 0.8), (444.0, 1.2), (633.0, 0.8), (633.0, 1.2)])
def test_default_path_with_the_declared_exposure_20_percent_off(true_us, factor, caplog):
    caplog.set_level(logging.INFO, logger="occ-rx")
    cfg = SimConfig(link=LinkParams(exposure_us=true_us), declared_exposure_us=round(true_us * factor, 1),
                    framing=Framing(data_bits=18), snr_db=20.0, source_rows=(0.05, 0.95),
                    seed=int(true_us * factor)).keep_columns(32)
    settings, _ = load_settings({}, None, env={})
    assert settings.equalizer == "auto" and settings.calibrate_every == 30
    dec = default_decoder_factory(cfg.scene(), settings)
    truth, got = [], []
    for frame, tr in simulate_frames(cfg, 40):
        res = dec.decode(frame)
        truth += tr
        got += [p.to_dict() for p in res.packets]
    s = score_packets(truth, got)
    # 18 data bits a packet, about 90 packets: 1,600 bits
    assert s.bits >= 1_600, s.describe()
    assert s.ber <= 1e-3 and s.false_packets == 0, f"{s.describe()}, missed {s.missed}"
    assert abs(res.exposure_us / true_us - 1) < 0.01  # decoded with the measured exposure, not the declared
