"""Build-time layout only (metadata is in pyproject.toml): the top-level models/ folder travels in the
wheel as the package data of ``receiver.models``, found with importlib.resources
(``receiver.equalizers.models.default_models_dir``)."""

from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["receiver", "receiver.*", "trainer", "trainer.*"]) + ["receiver.models"],
    package_dir={"receiver.models": "models"},
    package_data={"receiver": ["py.typed"], "receiver.models": ["*.onnx", "*.json"]},
)
