"""occ-rx trainer: offline synthetic data, CAE training, ONNX export (torch).

A one-way stack (README, "Layout"): generator -> data -> nets (one registry of topologies) ->
config -> checkpoint, check (the chip-accuracy bar) -> export -> train (occ-train) ->
make_models, quantize, reproduce, hpo (imported by nothing).  May import :mod:`receiver`
(framing, link parameters, the exposure model); the receiver never imports this package.
The evaluation (occ-eval) needs no torch and lives in ``receiver.tools.evaluation``.
"""
