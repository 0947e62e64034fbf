"""The CAE topologies of docs/spec.md section 4 and the MLP baseline."""

import pytest
import torch

from trainer import nets


@pytest.mark.parametrize("topology,expected", [("cae2", 79_185), ("cae3", 114_689)])
def test_parameter_counts_match_the_paper(topology, expected):
    assert nets.count_params(nets.build(topology)) == expected == nets.TOPOLOGIES[topology].params


@pytest.mark.parametrize("topology", ["cae2", "cae3"])
@pytest.mark.parametrize("batch", [1, 3, 7])
def test_output_shape_equals_input_shape(topology, batch):
    torch.manual_seed(0)
    m = nets.build(topology).eval()
    x = torch.randn(batch, 1, 256, 16)
    with torch.no_grad():
        y = m(x)
    assert y.shape == x.shape
    assert torch.all((y > 0) & (y < 1)), "sigmoid output must lie in (0, 1)"


def test_layer_shapes_follow_table_3():
    m = nets.build("cae3").eval()
    x = torch.zeros(1, 1, 256, 16)
    with torch.no_grad():
        z = m.encoder(x)
    assert z.shape == (1, 32, 64, 2)  # 256x16 -> /2x2 -> /1x2 -> /2x2
    m2 = nets.build("cae2").eval()
    with torch.no_grad():
        assert m2.encoder(x).shape == (1, 56, 64, 4)


def test_even_kernel_pads_like_keras_same():
    # Keras 'same', kernel 4: one row of padding before, two after, so output row i sees input rows i-1..i+2.
    conv = nets.conv_same(1, 1, (4, 1))
    with torch.no_grad():
        conv[1].weight.fill_(1.0)
        conv[1].bias.zero_()
        x = torch.zeros(1, 1, 20, 1)
        x[0, 0, 10, 0] = 1.0
        y = conv(x)[0, 0, :, 0]
    assert y.shape[0] == 20
    assert torch.nonzero(y).flatten().tolist() == [8, 9, 10, 11]
    # the transposed ('TConv') variant mirrors it: output row i sees input rows i-2..i+1
    tconv = nets.conv_same(1, 1, (4, 1), transposed=True)
    with torch.no_grad():
        tconv[1].weight.fill_(1.0)
        tconv[1].bias.zero_()
        y = tconv(x)[0, 0, :, 0]
    assert torch.nonzero(y).flatten().tolist() == [9, 10, 11, 12]


def test_window_validity_of_layouts():
    assert nets.cae.valid_for_window(nets.cae.CAE2) and nets.cae.valid_for_window(nets.cae.CAE3)
    bad = nets.cae.CAEConfig((nets.cae.Stage(8, (3, 3), (4, 4)), nets.cae.Stage(8, (3, 3), (4, 4)), nets.cae.Stage(8, (3, 3), (4, 4))),
                         (3, 3))
    assert not nets.cae.valid_for_window(bad)  # 64 columns of pooling on a 16-column window


def test_config_round_trips_through_dict():
    for cfg in (nets.cae.CAE2, nets.cae.CAE3):
        assert nets.cae.CAEConfig.from_dict(cfg.to_dict()) == cfg


def test_mlp_is_younus_layout_and_slides_one_row_at_a_time():
    m = nets.build("mlp").eval()
    assert nets.count_params(m) == 500 * 200 + 200 + 200 + 1
    x = torch.randn(2, 1, 600)
    with torch.no_grad():
        y = m(x)
        assert y.shape == (2, 1, 101)
        # output k is the dense network applied to x[k : k + 500]
        k = 37
        h = torch.relu(x[0, 0, k : k + 500] @ m.hidden.weight[:, 0, :].T + m.hidden.bias)
        ref = torch.sigmoid(h @ m.out.weight[0, :, 0] + m.out.bias)
    assert torch.allclose(y[0, 0, k], ref[0], atol=1e-6)


def test_unknown_topology_is_refused():
    with pytest.raises(ValueError, match="unknown topology"):
        nets.build("cae9")


@pytest.mark.parametrize("name", sorted(nets.TOPOLOGIES))
def test_every_registered_topology_builds_exports_and_reads_back(tmp_path, name):
    """The registry is the one place a topology is added: building, the card's fields, the ONNX export and
    reading its weights back all go through it (no test per family needed)."""
    from trainer import export
    from trainer.config import TrainConfig, TrainResult

    torch.manual_seed(0)
    model = nets.build(name).eval()
    assert nets.topology_of(model) == name
    if nets.TOPOLOGIES[name].params is not None:
        assert nets.count_params(model) == nets.TOPOLOGIES[name].params
    arch = nets.family_of(model).card_fields(model)["architecture"]
    assert nets.build(name, arch).state_dict().keys() == model.state_dict().keys()
    res = TrainResult(model, [{"epoch": 0, "train_loss": 0.1, "val_loss": 0.1, "seconds": 1.0}], 0.1, 0, 1, 1.0,
                      "test", TrainConfig(topology=name, pairs=10, epochs=1))
    card = export.export_trained(res, tmp_path / f"{name}.onnx", version="t")
    assert card["topology"] == name and card["architecture"] == arch
    back = export.load_onnx_weights(tmp_path / f"{name}.onnx")
    assert type(back) is type(model)
    for a, b in zip(model.state_dict().values(), back.state_dict().values()):
        assert torch.equal(a, b)
