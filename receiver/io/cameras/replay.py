"""Replay a capture directory (docs/spec.md section 2) as if it were a camera."""

from __future__ import annotations

import os
import time
from typing import Callable

from receiver.io.capture import Capture, CaptureError, open_capture
from receiver.types import Frame, SceneInfo
from receiver.io.cameras.base import BadFrame, Camera, CameraUnavailable, EndOfStream


class ReplayCamera(Camera):
    """Frames of a capture directory, in order.

    Args:
        directory: the capture directory.
        pace: deliver frames at the capture's frame rate (as a live camera would); the
            source then counts as live, so frames the decoder cannot keep up with are dropped
            and counted.  Without it frames come as fast as the decoder takes them.
        adjust: ``adjust(scene) -> scene`` applies command-line overrides (link, framing, ...)
            to the scene read from ``capture.json``.
    """

    name = "replay"
    #: the longest wait between two paced frames, in frame periods (1 to 10 s): a gap in the
    #: timestamps (a recording paused for hours) is logged and skipped, not slept through
    MAX_GAP_FRAMES = 5.0

    def __init__(self, directory: str | os.PathLike[str], pace: bool = False,
                 adjust: Callable[[SceneInfo], SceneInfo] | None = None) -> None:
        super().__init__()
        self.directory = directory
        self.pace = bool(pace)
        self.live = self.pace
        self.adjust = adjust
        self._exposure_override: float | None = None
        self._capture: Capture | None = None
        self._scene: SceneInfo | None = None
        self._first = 0  # where start() begins (skip_to)
        self._next = 0
        self._t0: float | None = None
        self.gaps = 0  # timestamp gaps not slept through

    @property
    def scene(self) -> SceneInfo:
        if self._scene is None:
            raise RuntimeError("ReplayCamera.scene is known after start()")
        return self._scene

    def expected_scene(self) -> SceneInfo | None:
        """The capture's declared scene with the overrides, as start() will set it (None for a capture
        that cannot be opened: start() reports that)."""
        try:
            declared = open_capture(self.directory).scene
        except CaptureError:
            return None
        return self.adjust(declared) if self.adjust else declared

    def start(self) -> None:
        try:
            self._capture = open_capture(self.directory)
        except CaptureError as e:
            raise CameraUnavailable(str(e)) from e
        assert self._capture is not None
        declared = self._capture.scene
        scene = self.adjust(declared) if self.adjust else declared
        self._scene = scene
        ex = scene.link.exposure_us
        self._exposure_override = ex if ex != declared.link.exposure_us else None
        self._next = min(self._first, len(self._capture))
        self._t0 = None
        if len(self._capture) == 0:
            self.warn(f"{self.directory}: the capture holds no frames")

    def skip_to(self, index: int) -> None:
        """Begin at frame ``index`` (SIGHUP during a replay resumes there: no packet twice)."""
        self._first = max(0, int(index))
        if self._capture is not None:
            self._next = min(self._first, len(self._capture))

    def __len__(self) -> int:
        return len(self._capture) if self._capture is not None else 0

    def read(self, timeout: float = 2.0) -> Frame:
        cap = self._capture
        if cap is None:
            raise RuntimeError("ReplayCamera.read() before start()")
        i = self._next
        if i >= len(cap):
            raise EndOfStream()
        self._next += 1
        if self.pace:
            t_frame = (cap.timestamp_ns(i) - cap.timestamp_ns(self._first)) / 1e9
            if self._t0 is None:
                self._t0 = time.monotonic() - t_frame
            delay = self._t0 + t_frame - time.monotonic()
            longest = min(10.0, max(1.0, self.MAX_GAP_FRAMES / self.scene.fps))
            if delay > longest:
                self.gaps += 1
                self.warn(f"{self.directory}: a {delay:.1f} s gap in the timestamps before frame {i}; "
                          f"waiting {longest:.1f} s instead")
                self._t0 -= delay - longest  # later frames keep their spacing after the gap
                delay = longest
            if delay > 0:
                time.sleep(delay)
        try:
            frame = cap.read_frame(i)
        except CaptureError as e:
            raise BadFrame(str(e), index=i) from e
        if self._exposure_override is not None:
            frame.exposure_us = self._exposure_override  # an override beats the declared exposure
        return frame

    def stop(self) -> None:
        """Stop; a later start() goes on from the next frame (a camera restart replays nothing twice)."""
        if self._capture is not None:
            self._first = self._next
        self._capture = None
