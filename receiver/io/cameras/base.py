"""The camera interface every frame source honours (live cameras and replay).

A camera is started, gives frames with their metadata (index, timestamp, the exposure the
sensor really used) one ``read()`` at a time, and is stopped.  Three kinds of trouble are
told apart, because the daemon treats them differently:

* :class:`EndOfStream` - a finite source (replay) has no more frames: stop normally;
* :class:`BadFrame` - this one frame is corrupt: report it, skip it, go on;
* :class:`CameraError` (and :class:`CameraTimeout`) - the camera failed: restart it with
  back-off.  The daemon treats any other exception of ``start()`` or ``read()`` the same way
  (a backend may raise ``RuntimeError`` or ``OSError``).  :class:`CameraUnavailable` is a
  configuration problem (a missing library, bad settings) and stops the daemon with a clear
  message and exit status 2.
"""

from __future__ import annotations

import abc
import logging

from receiver.types import Frame, SceneInfo


class CameraError(RuntimeError):
    """The camera failed; restarting it may help."""


class CameraTimeout(CameraError):
    """No frame came in time."""


class CameraUnavailable(RuntimeError):
    """The chosen backend cannot work here at all (library missing, bad settings)."""


class EndOfStream(Exception):
    """A finite source has delivered its last frame."""


class BadFrame(Exception):
    """One frame could not be read; the source goes on with the next one."""

    def __init__(self, message: str, index: int | None = None):
        super().__init__(message)
        self.index = index


class Camera(abc.ABC):
    """A frame source.  ``scene`` is valid after :meth:`start`."""

    name: str = "camera"
    #: True for sources that run in real time (frames are lost when the decoder lags);
    #: False for replay at full speed (the reader waits for the decoder instead).
    live: bool = True
    MAX_WARNINGS = 32

    def __init__(self) -> None:
        self.log = logging.getLogger(f"occ-rx.camera.{self.name}")
        self.warnings: list[str] = []  # the latest MAX_WARNINGS warnings (bounded: a daemon runs for months)
        self._logged: set[str] = set()

    def warn(self, message: str) -> None:
        """Keep and log a warning; the same text again (a camera restarted every 30 s for days) goes
        to the debug log only, so the log stays bounded."""
        self.warnings.append(message)
        del self.warnings[:-self.MAX_WARNINGS]
        if message in self._logged:
            self.log.debug("%s (again)", message)
            return
        if len(self._logged) >= 8 * self.MAX_WARNINGS:
            self._logged.clear()
        self._logged.add(message)
        self.log.warning("%s", message)

    @property
    @abc.abstractmethod
    def scene(self) -> SceneInfo:
        """What the receiver must know about the frames (size, link timing, gamma, ...)."""

    def expected_scene(self) -> SceneInfo | None:
        """The scene the frames will have, as far as it is known before :meth:`start`; None where
        only start() can tell.  The daemon builds and warms the decoder on it before it starts the
        camera, so that the first frames a live camera delivers are decoded in time; ``scene`` after
        start() is what counts (the daemon rebuilds the decoder if it differs)."""
        return None

    @abc.abstractmethod
    def start(self) -> None:
        """Open the device and start streaming; raises CameraError or CameraUnavailable."""

    @abc.abstractmethod
    def read(self, timeout: float = 2.0) -> Frame:
        """The next frame; raises EndOfStream, BadFrame, CameraTimeout or CameraError."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop streaming and release the device (safe to call twice)."""

    def skip_to(self, index: int) -> None:
        """Begin at frame ``index`` (a replay resumed after SIGHUP); live cameras have no position."""

    def __enter__(self) -> "Camera":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
