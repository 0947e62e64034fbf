"""Every shipped model: its card, its metadata, and its accuracy through onnxruntime.

The accuracy bar (issue 3): on fresh synthetic windows of the model's own
exposure at high SNR (30 dB, camera domain, docs/spec.md section 1), hard chip
decisions (mean output over each chip's central rows) are right for at least
99.9 % of at least 20,000 chips.  Every chip wholly inside a 256-row window
counts, the window-edge chips included.
"""

import json
from pathlib import Path

import pytest

from receiver.equalizers import models
from trainer import check, make_models, nets

MODELS = Path(__file__).resolve().parents[2] / "models"
REQUIRED = [f"{t}_{e:g}us" for t in ("cae2", "cae3") for e in make_models.EXPOSURES_US]
# models of one scene (<topology>_<exposure>us); the scene-general model is checked below
SHIPPED = sorted(p.stem for p in MODELS.glob("*_*us.onnx"))
GENERAL = sorted(p.stem for p in MODELS.glob("*.onnx") if "_" not in p.stem)


@pytest.mark.parametrize("name", REQUIRED)
def test_required_model_is_shipped(name):
    assert (MODELS / f"{name}.onnx").is_file(), f"models/{name}.onnx is missing (make models)"
    assert (MODELS / f"{name}.json").is_file(), f"models/{name}.json (its card) is missing"


@pytest.mark.parametrize("name", SHIPPED)
def test_card_and_metadata_agree(name):
    m = models.load_onnx(MODELS / f"{name}.onnx")
    card = json.loads((MODELS / f"{name}.json").read_text())
    info = m.info
    assert info.topology == card["topology"] and name.startswith(info.topology)
    assert info.exposure_us == card["scene"]["exposure_us"] == float(name.split("_")[1][:-2])
    assert info.row_period_us == pytest.approx(18.904) and info.symbol_us == pytest.approx(94.5)
    expected = nets.TOPOLOGIES[info.topology].params if info.topology in nets.TOPOLOGIES else None
    if expected is not None:
        assert info.params == expected
    assert info.val_loss == pytest.approx(card["val_loss"])
    for key in ("data", "training", "reproduce", "chip_check"):
        assert key in card, f"card of {name} lacks {key}"
    assert card["training"]["machine"] and card["training"]["seconds"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_model_decides_chips_at_high_snr(name):
    acc = check.measure_chip_accuracy(MODELS / f"{name}.onnx", n_chips=20_000, snr_db=30.0, seed=777)
    assert acc["chips"] >= 20_000
    assert acc["accuracy"] >= 0.999, f"{name}: {acc['errors']} chip errors in {acc['chips']} chips"


#: the scene-general families: file stem prefix -> the topology the receiver's equalizer asks for
FAMILIES = {"cae-general-": "cae-general", "cae-fast-": "cae-general-fast"}


@pytest.mark.parametrize("name", GENERAL)
def test_the_scene_general_model_is_shipped_with_its_card(name):
    for prefix in FAMILIES:
        assert {f"{prefix}{band}" for band in ("low", "mid", "high")} <= set(GENERAL)
    prefix = next((p for p in FAMILIES if name.startswith(p)), None)
    assert prefix is not None, f"{name}: not a member of {sorted(FAMILIES)}"
    m = models.load_onnx(MODELS / f"{name}.onnx")
    card = json.loads((MODELS / f"{name}.json").read_text())
    # a family's members (-low, -mid, -high) share the topology the receiver asks for
    assert m.info.topology == card["topology"] == ("cae-general-int8" if name.endswith("-int8") else FAMILIES[prefix])
    assert card["name"] == name
    assert m.info.general["validated"]["esr"] == tuple(card["general"]["validated"]["esr"])
    assert m.info.params == card["params"] and m.info.val_loss == pytest.approx(card["val_loss"])
    for key in ("data", "training", "reproduce", "chip_check"):
        assert key in card, f"card of {name} lacks {key}"
    t = card["training"]
    assert t["machine"] and t["seconds"] > 0 and t["stopped"]
    assert len(t["validation_curve"]) == t["epochs_run"] >= 1
    assert card["reproduce"].startswith("python -m trainer.general")


@pytest.mark.slow
@pytest.mark.parametrize("name", GENERAL)
def test_the_general_models_chip_check_is_what_its_card_says(name):
    from trainer import general

    card = json.loads((MODELS / f"{name}.json").read_text())
    m = models.load_onnx(MODELS / f"{name}.onnx")
    c = card["chip_check"]
    acc = general.chip_check(m.run, c["esr"], c["rows_per_chip"], c["snr_db"], c["windows"])
    assert acc["chips"] >= 20_000
    assert acc == c  # same windows (fixed seed), same model: the card's figure is reproducible
