"""occ-train --topology cae1d: the column-combining CAE through the one training loop.

Edge augmentation (windows crossing a source's edge, loss masked on their dark
rows), the 1-D head's one-column loss, checkpoints, the exported model and its
card, and the shipped cae1d cards' commands.
"""

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from receiver.equalizers import models
from receiver.equalizers.windows import zscore
from trainer import data, export, nets, reproduce, train
from trainer.config import TrainConfig

MODELS = Path(__file__).resolve().parents[2] / "models"
TINY = dict(topology="cae1d", pairs=80, val_fraction=0.2, batch_size=16, threads=1, progress=False, seed=4,
            patience=10, snr_db=(20.0, 40.0), edge_fraction=1.0, edge_rows=40)


@pytest.fixture(scope="module")
def split():
    return data.make_split(data.make_config(444.0, snr_db=(20.0, 40.0)), 80, 0.2, seed=4)


def test_edge_augment_darkens_a_block_at_one_end_and_masks_exactly_it():
    x = zscore(np.random.default_rng(1).normal(size=(40, 1, 256, 16)).astype(np.float32))
    xa, mask = data.edge_augment(x, np.random.default_rng(2), 1.0, 30)
    assert mask.shape == (40, 1, 256, 1) and set(np.unique(mask)) == {0.0, 1.0}
    for i in range(40):
        dark = np.nonzero(mask[i, 0, :, 0] == 0)[0]
        assert 1 <= len(dark) <= 30 and np.all(np.diff(dark) == 1)  # one block of 1..30 rows ...
        assert dark[0] == 0 or dark[-1] == 255  # ... at the top or the bottom
        lit = mask[i, 0, :, 0] == 1
        assert xa[i, 0, ~lit].mean() < xa[i, 0, lit].min()  # darker than every lit pixel
    assert np.allclose(xa.mean(axis=(1, 2, 3)), 0, atol=1e-4) and np.allclose(xa.std(axis=(1, 2, 3)), 1, atol=1e-3)
    # fraction 0: nothing changes, but the same first draw is taken (the batch order downstream stays put)
    rng, ref = np.random.default_rng(3), np.random.default_rng(3)
    same, ones = data.edge_augment(x, rng, 0.0, 30)
    ref.random(len(x))
    assert np.array_equal(same, x) and np.all(ones == 1) and rng.random() == ref.random()


def _loop_masks(cfg, sp):
    """The masks the training loop draws: the batch-order generator, then edge_augment per batch (one epoch)."""
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(sp.x_train))
    masks = np.empty((len(sp.x_train), 1, 256, 1), np.float32)
    for s in range(0, len(order), cfg.batch_size):
        idx = order[s : s + cfg.batch_size]
        masks[idx] = data.edge_augment(sp.x_train[idx], rng, cfg.edge(), cfg.edge_rows)[1]
    val_x, val_mask = data.edge_augment(sp.x_val, np.random.default_rng(cfg.seed + 1), cfg.edge(), cfg.edge_rows)
    return masks, val_x, val_mask


def test_the_loop_takes_no_loss_on_masked_rows(split):
    cfg = TrainConfig(epochs=1, **TINY)
    masks, val_x, val_mask = _loop_masks(cfg, split)
    assert (masks == 0).any() and (val_mask == 0).any()
    ref = train.train(cfg, split=split)
    # wrong targets on every masked row, training and validation: not one weight or loss moves
    flip = lambda y, m: np.where(m == 0, 1 - y, y).astype(np.float32)  # noqa: E731
    bad = data.Split(split.x_train, flip(split.y_train, masks), split.x_val, flip(split.y_val, val_mask))
    res = train.train(cfg, split=bad)
    losses = lambda r: [(h["train_loss"], h["val_loss"]) for h in r.history]  # noqa: E731
    assert losses(res) == losses(ref)
    for a, b in zip(ref.model.state_dict().values(), res.model.state_dict().values()):
        assert torch.equal(a, b)
    # the validation loss is the masked MSE of the 1-D head over the fixed draw
    with torch.no_grad():
        d = (ref.model.profile(torch.from_numpy(val_x)) - torch.from_numpy(split.y_val[..., :1])) ** 2
    assert ref.best_val == pytest.approx(float((d * torch.from_numpy(val_mask)).sum() / val_mask.sum()), rel=1e-5)
    # control: one wrong target on an unmasked row does move the weights
    y = split.y_train.copy()
    i, row = np.argwhere(masks[:, 0, :, 0] == 1)[0]
    y[i, 0, row] = 1 - y[i, 0, row]
    moved = train.train(cfg, split=data.Split(split.x_train, y, split.x_val, split.y_val))
    assert any(not torch.equal(a, b) for a, b in zip(ref.model.state_dict().values(), moved.model.state_dict().values()))


def test_cae1d_checkpoint_resumes_to_the_same_weights_and_onnx_fine_tunes(tmp_path, split):
    cfg = TrainConfig(epochs=2, **{**TINY, "edge_fraction": 0.3})
    full = train.train(cfg, split=split)
    ck = tmp_path / "run.pt"
    train.train(replace(cfg, epochs=1), checkpoint=ck, split=split)
    resumed = train.train(cfg, checkpoint=ck, resume=True, split=split)
    assert [h["val_loss"] for h in resumed.history] == [h["val_loss"] for h in full.history]
    for a, b in zip(full.model.state_dict().values(), resumed.model.state_dict().values()):
        assert torch.equal(a, b)
    # an exported cae1d is a starting point for the next exposure, as its checkpoint is
    onnx_path = tmp_path / "parent.onnx"
    export.export_trained(full, onnx_path)
    back = export.load_onnx_weights(onnx_path)
    assert isinstance(back, nets.column.ColumnCAE)
    for a, b in zip(full.model.state_dict().values(), back.state_dict().values()):
        assert torch.equal(a, b)
    for init in (onnx_path, ck):
        child = train.train(replace(cfg, epochs=1, init_from=str(init)), split=split)
        assert child.history[0]["epoch"] == -1 and child.history[0]["val_loss"] == pytest.approx(full.best_val)


def test_occ_train_cae1d_writes_a_model_the_receiver_loads_and_a_card_like_the_shipped_ones(tmp_path):
    out = tmp_path / "cae1d_444us.onnx"
    argv = ["--topology", "cae1d", "--exposure-us", "444", "--pairs", "48", "--epochs", "1", "--threads", "1",
            "--quiet", "--out", str(out)]
    assert train.main(argv) == 0
    m = models.load_onnx(out)
    assert m.info.topology == "cae1d" and m.info.exposure_us == 444.0 and m.info.params == 61_513
    z = zscore(np.random.default_rng(0).normal(size=(3, 1, 256, 16)).astype(np.float32))
    y = m.run(z)
    assert y.shape == (3, 1, 256, 16) and np.isfinite(y).all() and np.all(y == y[..., :1])
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["topology"] == "cae1d" and card["name"] == "cae1d_444us"
    assert card["macs_per_window"] == nets.column.macs_per_window() and card["architecture"]["layout"] == nets.column.LAYOUT
    assert card["data"]["edge_augmentation"] == {"fraction": 0.3, "max_dark_rows": 60}  # cae1d's default
    assert card["chip_check"]["chips"] >= 20_000 and "passed" in card["chip_check"]
    assert card["reproduce"] == "occ-train " + " ".join(argv) and (tmp_path / "cae1d_444us.pt").exists()
    assert m.info.card["topology"] == "cae1d" and "chip_check" in m.info.card  # the card inside the model too
    shipped = json.loads((MODELS / "cae1d_161us.json").read_text())
    assert list(card) == list(shipped)  # the same fields, in the same order
    for part in ("architecture", "scene", "data", "training"):
        assert list(card[part]) == list(shipped[part]), part


def test_edge_augmentation_is_refused_for_the_mlp(capsys):
    assert train.main(["--topology", "mlp", "--edge-fraction", "0.3", "--quiet"]) == 2
    assert "edge-fraction" in capsys.readouterr().err


@pytest.mark.parametrize("card_path", sorted(MODELS.glob("cae1d*.json")), ids=lambda p: p.stem)
def test_shipped_cae1d_cards_record_occ_train_commands_that_match_them(card_path):
    card = json.loads(card_path.read_text())
    text = json.dumps(card)
    assert "nets1d" not in text
    if card["topology"].endswith("-int8"):  # the int8 models: re-made by quantising the float model
        assert card["reproduce"].startswith("python -m trainer.quantize ")
        return
    steps = reproduce.commands(card_path)
    assert all(s[:3] == [sys.executable, "-m", "trainer.train"] for s in steps)
    cfgs = [train.config_from_args(train.build_parser().parse_args(s[3:])) for s in steps]
    last = cfgs[-1]  # the card describes the last run
    assert all(c.topology == card["topology"] and c.threads == 1 for c in cfgs)
    assert last.exposure_us == card["scene"]["exposure_us"] and last.pairs == card["data"]["pairs"]
    assert last.seed == card["data"]["seed"] and list(last.snr_db) == card["data"]["snr_db"]
    assert last.edge() == card["data"]["edge_augmentation"]["fraction"]
    assert last.edge_rows == card["data"]["edge_augmentation"]["max_dark_rows"]
    t = card["training"]
    assert (last.epochs, last.patience, last.lr, last.batch_size) == (t["max_epochs"], t["patience"], t["lr"],
                                                                       t["batch_size"])
    assert (last.init_from is None) == (t["init_from"] is None)
    assert f"--out models/{card['name']}.onnx" in card["reproduce"]
