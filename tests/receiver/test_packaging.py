"""The wheel a Pi installs: the receiver, the shipped models, and no torch among its requirements."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from receiver.equalizers import DEFAULT_CAE

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", str(ROOT),
                    "-w", str(out)], check=True, capture_output=True)
    (whl,) = out.glob("occ_rx-*.whl")
    return whl


def test_wheel_ships_the_receiver_and_every_model(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    assert "receiver/pipeline.py" in names and "receiver/equalizers/cae.py" in names
    assert "receiver/messages/codec.py" in names and "receiver/tx/cli.py" in names  # occ-tx runs on a Pi too
    # every module of the receiver's source tree (the layer folders included) is in the wheel
    modules = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "receiver").rglob("*.py"))
    missing = [m for m in modules if m not in names]
    assert not missing, f"not in the wheel: {missing[:5]}"
    shipped = sorted(p.name for p in (ROOT / "models").glob("*.onnx"))
    assert shipped, "no model in models/"
    for name in shipped:  # package data of receiver.models, beside the code (not a guessed data-files prefix)
        assert f"receiver/models/{name}" in names, f"{name} is not in the wheel"
        card = name.replace(".onnx", ".json")
        assert f"receiver/models/{card}" in names, f"{card} is not in the wheel"
    assert not any(".data/data/" in n for n in names), "nothing goes to the install prefix"


def test_installed_wheel_finds_its_models_by_importlib_resources(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    # the dependencies' folders: a venv's site-packages, and Debian's dist-packages where a Pi's apt numpy is
    deps = [p for p in sys.path if p.endswith(("site-packages", "dist-packages"))]
    code = ("import sys; sys.path[:0] = [sys.argv[1]]; sys.path += sys.argv[2:]; "
            "from receiver.equalizers.models import default_models_dir, available_models, choose_model; "
            "from receiver.phy.link import LinkParams; "
            "d = default_models_dir(); info, _ = choose_model(LinkParams()); "
            "print(d, len(available_models()), info.path.name)")
    # -S: no site-packages .pth files (the checkout's editable install stays out); run away from the checkout
    r = subprocess.run([sys.executable, "-S", "-c", code, str(target), *deps], capture_output=True, text=True,
                       cwd=tmp_path, env={"PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    d, n, chosen = r.stdout.split()
    assert Path(d) == target / "receiver" / "models"
    assert int(n) == len(list((ROOT / "models").glob("*.onnx")))
    assert chosen.startswith(DEFAULT_CAE)  # the cae equalizer's topology (no cae2 default)


def test_models_dir_environment_variable_wins(tmp_path, monkeypatch):
    from receiver.equalizers.models import default_models_dir

    monkeypatch.setenv("OCC_RX_MODELS", str(tmp_path))
    assert default_models_dir() == tmp_path


def test_receiver_requirements_exclude_torch(wheel):
    meta = zipfile.ZipFile(wheel).read(next(n for n in zipfile.ZipFile(wheel).namelist() if n.endswith("METADATA")))
    reqs = [line for line in meta.decode().splitlines() if line.startswith("Requires-Dist:")]
    base = [r for r in reqs if "extra ==" not in r]
    assert {r.split()[1].split(">")[0].split("=")[0].lower() for r in base} == {
        "numpy", "onnxruntime", "opencv-contrib-python-headless", "pyserial", "reedsolo"}
    assert any("torch" in r and 'extra == "train"' in r for r in reqs)


def test_receiver_never_imports_torch_or_trainer():
    code = ("import sys, receiver.service.cli, receiver.pipeline, receiver.service.daemon, receiver.tools.bench, receiver.tools.simulate, "
            "receiver.equalizers.cae, receiver.equalizers.mlse, receiver.equalizers.calibration, receiver.equalizers.models, "
            "receiver.tx.cli, receiver.tx.targets, receiver.messages.codec; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'trainer')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr


def test_pi_extra_keeps_numpy_1_opencv_on_bookworm(wheel):
    """The 'pi' extra: on Python 3.11 (Bookworm, apt numpy 1.24) numpy < 2 and an OpenCV built for numpy 1."""
    meta = zipfile.ZipFile(wheel).read(next(n for n in zipfile.ZipFile(wheel).namelist()
                                            if n.endswith("METADATA"))).decode()
    pi = [line for line in meta.splitlines() if line.startswith("Requires-Dist:") and 'extra == "pi"' in line]
    assert any("numpy<2" in x and "python_version < \"3.12\"" in x for x in pi), pi
    assert any("opencv-contrib-python-headless" in x and "<4.12" in x for x in pi), pi


def test_trainer_entry_point_says_what_is_missing():
    code = ("import sys; sys.modules['torch'] = None\n"  # as on a Pi: no torch
            "from trainer.entry import train\n"
            "sys.exit(train(['--help']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "occ-train: needs torch" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
