"""The picamera2 STAND-IN for tests: ``import picamera2_standin`` is
:mod:`receiver.io.cameras.picamera2_standin` (it lives in the receiver so that ``occ-rx bench``
can time the frame path through it; it is not picamera2 and is never used for a live camera)."""

import sys

from receiver.io.cameras import picamera2_standin as _standin

sys.modules[__name__] = _standin
