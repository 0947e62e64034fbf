"""The cheaper CAE variants (issue 8): the column-combining cae1d, cae1d-lite and their int8-quantised models.

Each shipped variant goes through the real decode pipeline (occ-sim frames ->
FrameDecoder -> packets scored per docs/spec.md section 1) and must decode the
reference scene (444 us, 20 dB camera-domain SNR, sRGB 8-bit) without a bit
error over at least 20,000 data bits.
"""

from pathlib import Path

import numpy as np
import pytest
import torch

from receiver.equalizers import models
from receiver.equalizers import EQUALIZERS
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameDecoder
from receiver.tools.simulate import SimConfig, simulate_frames
from trainer import nets
from receiver.tools.scoring import Score, score_packets

MODELS = Path(__file__).resolve().parents[2] / "models"
FAST = ["cae1d", "cae1d-int8", "cae1d-lite", "cae1d-lite-int8"]


def test_column_cae_shapes_and_identical_columns():
    net = nets.build("cae1d").eval()
    x = torch.randn(3, 1, 256, 16)
    with torch.no_grad():
        y = net(x)
    assert y.shape == (3, 1, 256, 16)
    assert torch.all((y >= 0) & (y <= 1))
    assert torch.equal(y, y[..., :1].expand_as(y))  # one profile, broadcast over the columns
    # the first layer really combines the columns: permuting them changes the output
    with torch.no_grad():
        assert not torch.allclose(net(x.flip(3)), y)


def test_column_cae_mac_count_by_hand():
    cfg = nets.column.CAE1DConfig(filters=(4, 8), kernels=(3, 5), out_kernel=7)
    by_hand = (256 * 4 * 1 * 3 * 16  # 3x16 valid over the columns, 256 rows
               + 128 * 8 * 4 * 5  # after a 2x1 pool
               + 64 * 8 * 8 * 5  # decoder, innermost
               + 128 * 4 * 8 * 3  # decoder, after 2x1 upsampling
               + 256 * 1 * 4 * 7)  # head
    assert nets.column.macs_per_window(cfg, 256, 16) == by_hand


def test_lite_layout_shapes_and_mac_count():
    cfg = nets.TOPOLOGIES["cae1d-lite"].config
    net = nets.build("cae1d-lite").eval()
    with torch.no_grad():
        y = net(torch.randn(2, 1, 256, 16))
    assert y.shape == (2, 1, 256, 1)  # one output column, no in-graph broadcast
    by_hand = (256 * 16 * 1 * 9 * 16 + 128 * 32 * 16 * 7 + 64 * 32 * 32 * 5  # encoder
               + 32 * 32 * 32 * 5 + 64 * 32 * 32 * 7 + 128 * 16 * 32 * 9  # decoder, conv before each upsampling
               + 256 * 1 * 16 * 5)  # the 5-row head at full resolution
    assert nets.column.macs_per_window(cfg) == by_hand == 2_609_152
    assert nets.count_params(net) == 28_145
    assert nets.column.CAE1DConfig.from_dict(cfg.to_dict()) == cfg
    assert "out_columns" not in nets.column.CAE1D.to_dict()  # cae1d's cards keep their fields


def test_cae1d_frame_is_over_ten_times_cheaper_than_the_papers_in_macs():
    cae2 = nets.build("cae2")
    # the two-stage CAE, counted the same way: 46.8 M MACs per 256x16 window
    macs2 = 256 * 16 * (16 * 20) + 128 * 8 * (56 * 16 * 15) + 64 * 4 * (56 * 56 * 15) + 128 * 8 * (16 * 56 * 20) \
        + 256 * 16 * (1 * 16 * 20)
    assert nets.count_params(cae2) == 79_185
    assert macs2 > 8 * nets.column.macs_per_window()
    # the paper: six windows per 1080-row frame; cae1d over the lit rows of a 3/4-height source: four
    assert 6 * macs2 > 10 * 4 * nets.column.macs_per_window()


@pytest.mark.parametrize("equalizer", FAST)
def test_fast_variant_is_registered_and_shipped(equalizer):
    topo = EQUALIZERS[equalizer][1]
    info, warning = models.choose_model(LinkParams(exposure_us=444.0), topology=topo)
    assert info.topology == topo and warning is None
    m = models.load_onnx(info.path)
    z = np.random.default_rng(0).standard_normal((2, 1, 256, 16)).astype(np.float32)
    out = m.run(z)
    columns = 1 if topo.startswith("cae1d-lite") else 16  # cae1d-lite says once per row what every column carries
    assert out.shape == (2, 1, 256, columns) and np.isfinite(out).all()


@pytest.mark.parametrize("equalizer", FAST)
def test_fast_variant_decodes_reference_scene_without_errors(equalizer):
    cfg = SimConfig(link=LinkParams(exposure_us=444.0), snr_db=20.0, seed=21,
                    source_rows=(0.03, 0.97)).keep_columns(64)
    dec = FrameDecoder(cfg.scene(), equalizer=equalizer)
    total = Score()
    frames = 0
    for frame, truth in simulate_frames(cfg, 900):
        r = dec.decode(frame)
        decoded = [{"frame": p.frame, "row": p.row, "row_exact": p.row_exact, "data_bits": p.data_bits}
                   for p in r.packets]
        total = total + score_packets(truth, decoded)
        frames += 1
        if total.bits >= 20_000:
            break
    assert total.bits >= 20_000, f"only {total.bits} bits in {frames} frames"
    assert total.errors == 0, f"{equalizer}: {total.describe()}, {total.missed} missed packets"
    assert total.missed == 0 and total.decoded == total.packets
