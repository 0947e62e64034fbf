"""occ-rx: a rolling-shutter optical camera communication receiver.

The package runs on the Raspberry Pi and depends only on numpy, onnxruntime,
OpenCV and pyserial.  It never imports torch or :mod:`trainer`.
"""

__version__ = "0.1.0"
