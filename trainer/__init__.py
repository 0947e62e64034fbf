"""occ-rx trainer: offline synthetic data, CAE training, ONNX export, evaluation.

May import :mod:`receiver` (framing, link parameters, the exposure model);
the receiver never imports this package.
"""
