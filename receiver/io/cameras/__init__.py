"""Frame sources: live cameras (picamera2, V4L2) and capture replay, behind one interface.

Backends that need optional libraries import them only when chosen.
"""

from __future__ import annotations

from receiver.io.cameras.base import BadFrame, Camera, CameraError, CameraTimeout, CameraUnavailable, EndOfStream

BACKENDS = ("picamera2", "v4l2")

__all__ = ["BACKENDS", "BadFrame", "Camera", "CameraError", "CameraTimeout", "CameraUnavailable",
           "EndOfStream"]
