"""Equalizers: every one takes a :class:`RoiSignal` and returns an :class:`Equalized`.

``make_equalizer`` builds one by name; adding an equalizer means adding a module
here and a line to ``EQUALIZERS``, nothing else in the receiver changes.
"""

from __future__ import annotations

from receiver.equalizers.base import Equalized, Equalizer

from receiver.types import RoiSignal

#: the topology of the default equalizer ``cae``: the best CAE measured (docs/speed.md): more accurate
#: than the paper's configuration on the reference scenes and about 10x cheaper per whole frame (23x
#: in the equalize stage)
DEFAULT_CAE = "cae1d-lite-int8"

#: name -> (description, needs an ONNX model of this topology or None)
EQUALIZERS: dict[str, tuple[str, str | None]] = {
    "cae": (f"the default CAE: {DEFAULT_CAE} (column-combining, one output column, int8)", DEFAULT_CAE),
    "cae2": ("the paper's two-stage CAE", "cae2"),
    "cae3": ("the paper's three-stage CAE", "cae3"),
    "cae1d": ("the column-combining CAE: 256x16 windows, first layer spans the columns, then 1-D", "cae1d"),
    "cae1d-int8": ("cae1d with static int8 (QDQ, per-channel) quantisation", "cae1d-int8"),
    "cae1d-lite": ("a lighter cae1d: 16/32/32 filters, one output column (2.6 M MACs per window)", "cae1d-lite"),
    "cae1d-lite-int8": ("cae1d-lite with static int8 (QDQ, per-channel) quantisation", "cae1d-lite-int8"),
    "mlp": ("the 1-D MLP baseline of Younus et al.", "mlp"),
    "none": ("no equalization: standardise and threshold", None),
    "mlse": ("Viterbi sequence detection over the known exposure filter", None),
}


def model_topology(name: str) -> str | None:
    if name not in EQUALIZERS:
        raise ValueError(f"unknown equalizer {name!r}; choose one of {', '.join(EQUALIZERS)}")
    return EQUALIZERS[name][1]


def make_equalizer(name: str, model=None, **options) -> Equalizer:
    """An equalizer by name; ``model`` is the loaded ONNX model for model-based ones."""
    topology = model_topology(name)
    if topology is not None:
        if model is None:
            raise ValueError(f"equalizer {name!r} needs a {topology} model")
        if topology == "mlp":
            from receiver.equalizers.mlp import MlpEqualizer

            return MlpEqualizer(model, **options)
        from receiver.equalizers.cae import CaeEqualizer

        return CaeEqualizer(model, **options)
    if name == "none":
        from receiver.equalizers.plain import PlainEqualizer

        return PlainEqualizer()
    if name == "mlse":
        from receiver.equalizers.mlse import MlseEqualizer

        return MlseEqualizer(**options)
    raise AssertionError(name)


__all__ = ["DEFAULT_CAE", "EQUALIZERS", "Equalized", "Equalizer", "RoiSignal", "make_equalizer", "model_topology"]
