"""Equalizers: every one takes a :class:`RoiSignal` and returns an :class:`Equalized`.

``make_equalizer`` builds one by name; adding an equalizer means adding a module
here and a line to ``EQUALIZERS``, nothing else in the receiver changes.
"""

from __future__ import annotations

from receiver.equalizers.base import Equalized, Equalizer

from receiver.types import RoiSignal

#: the topology of the equalizer ``cae``: the scene-general CAE (issue 12; before it, cae1d-lite-int8,
#: the best per-exposure CAE measured, docs/speed.md).  The default equalizer is ``auto``, which runs
#: whichever of these models/validation.json shows holding at the scene.
DEFAULT_CAE = "cae-general"

#: the topology of ``cae-fast``: the convolution-only members of the scene-general family (no GRU): the same
#: inputs and outputs as ``cae``'s, cheaper per frame, sharper only where the validation table shows them
#: holding; auto runs whichever of the two holds at the scene at the lower cost (docs/auto.md, Session 19)
FAST_CAE = "cae-general-fast"

#: topologies of scene-general models (two input planes, receiver.equalizers.general)
GENERAL_TOPOLOGIES = (DEFAULT_CAE, FAST_CAE, "cae-general-int8")

#: name -> (description, needs an ONNX model of this topology or None)
EQUALIZERS: dict[str, tuple[str, str | None]] = {
    # the scene-general CAE (issue 12): any exposure and row period its card validates, one model
    # (receiver.equalizers.general; docs/training.md)
    "cae": ("the scene-general CAE: ROI resampled to 5 rows per chip, conditioned on the ESR, one model for "
            "every exposure and row period", DEFAULT_CAE),
    "cae-fast": ("cae's convolution-only sibling: the same inputs and bands, no recurrent layer, cheaper per frame",
                 FAST_CAE),
    "cae2": ("the paper's two-stage CAE", "cae2"),
    "cae3": ("the paper's three-stage CAE", "cae3"),
    "cae1d": ("the column-combining CAE: 256x16 windows, first layer spans the columns, then 1-D", "cae1d"),
    "cae1d-int8": ("cae1d with static int8 (QDQ, per-channel) quantisation", "cae1d-int8"),
    "cae1d-lite": ("a lighter cae1d: 16/32/32 filters, one output column (2.6 M MACs per window)", "cae1d-lite"),
    "cae1d-lite-int8": ("cae1d-lite with static int8 (QDQ, per-channel) quantisation", "cae1d-lite-int8"),
    "mlp": ("the 1-D MLP baseline of Younus et al.", "mlp"),
    "none": ("no equalization: standardise and threshold", None),
    "mlse": ("Viterbi sequence detection over the known exposure filter", None),
    # two equalizers: the CAE over the whole ROI, mlse only over the rows of the packets the CAE's packet
    # train shows missing (receiver/second_look.py)
    "cae+mlse": ("cae, then mlse over only the rows where the packet train shows a packet cae lost", DEFAULT_CAE),
    "cae-fast+mlse": ("cae-fast, then mlse over only the rows where the packet train shows a packet it lost",
                      FAST_CAE),
    # not an equalizer itself: per scene the cheapest of the above that models/validation.json shows
    # holding at the scene's ESR, rows per chip and measured SNR (receiver/equalizers/auto.py)
    "auto": ("per scene, the cheapest equalizer validated there (models/validation.json), else mlse", None),
}


#: equalizer names ``<first>+<second>`` (``cae+mlse``): the first runs on the whole ROI, the second on the rows
#: of the packets it lost or doubted (receiver/second_look.py, which the pipeline runs)
SEPARATOR = "+"


def split_name(name: str) -> tuple[str, str | None]:
    """``"cae+mlse"`` -> ``("cae", "mlse")``; a plain name -> ``(name, None)``."""
    first, sep, second = name.partition(SEPARATOR)
    return first, (second or None) if sep else None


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
        if topology in GENERAL_TOPOLOGIES:
            from receiver.equalizers.general import GeneralCaeEqualizer

            return GeneralCaeEqualizer(model, **options)
        from receiver.equalizers.cae import CaeEqualizer

        return CaeEqualizer(model, **options)
    if name == "none":
        from receiver.equalizers.plain import PlainEqualizer

        return PlainEqualizer()
    if name == "auto":
        raise ValueError("'auto' chooses an equalizer per scene: the pipeline (FrameDecoder) runs it")
    if name == "mlse":
        from receiver.equalizers.mlse import MlseEqualizer

        return MlseEqualizer(**options)
    raise AssertionError(name)


__all__ = ["DEFAULT_CAE", "EQUALIZERS", "FAST_CAE", "GENERAL_TOPOLOGIES", "Equalized", "Equalizer", "RoiSignal",
           "make_equalizer", "model_topology", "split_name"]
