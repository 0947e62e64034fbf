"""The capture thread: reads a camera into the bounded frame queue, survives the camera's faults.

What a camera raises decides what happens (see :mod:`receiver.io.cameras.base`):

* :class:`EndOfStream` ends the session normally (a replay's last frame);
* :class:`BadFrame` is one skipped, counted frame (``frames_bad``), logged rate-limited;
* :class:`CameraUnavailable` ends the session as a settings error (exit status 2);
* anything else (:class:`CameraError`, but also any unexpected ``RuntimeError`` or ``OSError``
  of a backend) is a camera fault: the camera is stopped and started again with back-off,
  forever, each retry counted in ``camera_restarts``; the daemon never exits for it.

A ``BaseException`` that still kills the thread (a bug, ``SystemExit`` from a library) is passed
to the decoding thread as :class:`End` with ``fatal`` set, so the daemon ends with exit status 1
(systemd restarts it) instead of waiting forever for frames.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass

from receiver.io.cameras.base import BadFrame, Camera, CameraUnavailable, EndOfStream
from receiver.service.ratelimit import WarningLimiter
from receiver.service.stats import Stats
from receiver.types import Frame

log = logging.getLogger("occ-rx")


@dataclass(frozen=True)
class End:
    """Queue marker: the source has ended.

    ``error``: why, when it was not a normal end; ``fatal``: the thread itself died
    (exit status 1) rather than the source being unusable (exit status 2).
    """

    error: str | None = None
    fatal: bool = False


QueueItem = Frame | End


class Busy:
    """When the camera's current call (``read()`` or ``start()``) began; None between calls.

    The daemon's stall detector reads it: a call that has not returned for ``stall-timeout``
    seconds is a hung camera, whether it hangs in ``read()`` or in a restart's ``start()``.
    """

    def __init__(self) -> None:
        self.since: float | None = None

    def stalled(self, timeout: float) -> float:
        """Seconds the current call has taken, if more than ``timeout``; else 0."""
        since = self.since
        took = 0.0 if since is None else time.monotonic() - since
        return took if took > timeout else 0.0


def start_with_backoff(camera: Camera, stop: threading.Event, stats: Stats, backoff: tuple[float, float],
                       limiter: WarningLimiter, waiting: threading.Event | None = None,
                       wait_first: bool = False, busy: Busy | None = None) -> bool:
    """Start ``camera``, retrying any fault but :class:`CameraUnavailable` with doubling delays.

    Returns True once it streams, False if ``stop`` was set first.  ``waiting`` is set while
    the camera is missing (the daemon shows it in systemd's STATUS=).  ``wait_first``: wait
    the first delay before the first try too (after a fault, a camera gets a moment to settle).
    """
    delay = backoff[0]
    if wait_first and stop.wait(delay):
        return False
    first = True
    busy = busy or Busy()
    while not stop.is_set():
        try:
            busy.since = time.monotonic()
            try:
                camera.start()
            finally:
                busy.since = None
            if waiting is not None and waiting.is_set():
                waiting.clear()
                log.info("camera %s is back", camera.name)
            return True
        except CameraUnavailable:
            raise
        except Exception as e:  # any fault of the backend: wait for the camera, do not crash-loop
            stats.add("camera_restarts")
            if waiting is not None:
                waiting.set()
            if first:
                log.warning("camera %s does not start (%s: %s); waiting for it, retrying with back-off up to "
                            "%g s", camera.name, type(e).__name__, e, backoff[1])
                first = False
            else:
                limiter.warn(f"camera {camera.name} still does not start ({type(e).__name__}: {e}); "
                             f"next try in {delay:.1f} s")
            _stop_quietly(camera)
            if stop.wait(delay):
                return False
            delay = min(delay * 2, backoff[1])
    return False


def _stop_quietly(camera: Camera) -> None:
    try:
        camera.stop()
    except Exception as e:  # a broken camera may fail to stop too; it is restarted anyway
        log.debug("camera stop failed: %s", e)


class CaptureThread:
    """Reads ``camera`` (already started) into ``frames`` until the source ends or ``stop`` is set.

    A live camera never waits for the decoder: when the queue is full the oldest waiting frame
    is dropped and counted (``frames_dropped``).  A replay at full speed waits instead.
    Every frame read is counted once in ``frames_in``; a frame that cannot be queued because
    the session stops is counted in ``frames_unprocessed``.
    """

    def __init__(self, camera: Camera, frames: "queue.Queue[QueueItem]", stats: Stats,
                 limiter: WarningLimiter, backoff: tuple[float, float] = (0.5, 30.0),
                 waiting: threading.Event | None = None) -> None:
        self.camera = camera
        self.frames = frames
        self.stats = stats
        self.limiter = limiter
        self.backoff = backoff
        self.waiting = waiting
        self.stop = threading.Event()
        self.busy = Busy()  # the camera call in progress (the daemon's stall detector reads it)
        self._thread = threading.Thread(target=self._run, name="capture", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout: float) -> bool:
        """Wait for the thread; True if it ended."""
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as e:  # noqa: BLE001 - whatever kills this thread must reach the daemon
            log.error("capture thread died: %s: %s", type(e).__name__, e)
            log.debug("details", exc_info=True)
            self._end(End(f"capture thread died: {type(e).__name__}: {e}", fatal=True))

    def _read(self) -> Frame:
        self.busy.since = time.monotonic()
        try:
            return self.camera.read()
        finally:
            self.busy.since = None

    def _loop(self) -> None:
        camera = self.camera
        while not self.stop.is_set():
            try:
                frame = self._read()
            except EndOfStream:
                self._end(End())
                return
            except BadFrame as e:
                self.stats.add("frames_bad")
                self.limiter.warn(f"bad frame skipped: {e}")
                continue
            except CameraUnavailable as e:
                self._end(End(str(e)))
                return
            except Exception as e:  # CameraError, or any unexpected error of a backend: restart it
                if self.stop.is_set():
                    return  # the daemon stopped the camera under a hanging read()
                self.stats.add("camera_restarts")
                self.limiter.warn(f"camera {camera.name} failed ({type(e).__name__}: {e}); restarting it")
                _stop_quietly(camera)
                if not start_with_backoff(camera, self.stop, self.stats, self.backoff, self.limiter,
                                          self.waiting, wait_first=True, busy=self.busy):
                    return
                log.info("camera %s restarted", camera.name)
                continue
            self.stats.add("frames_in")
            self._put(frame)

    def _put(self, frame: Frame) -> None:
        if self.camera.live:
            while True:
                try:
                    self.frames.put_nowait(frame)
                    return
                except queue.Full:
                    try:
                        self.frames.get_nowait()  # the oldest waiting frame makes room
                        self.stats.add("frames_dropped")
                    except queue.Empty:
                        pass
        while not self.stop.is_set():
            try:
                self.frames.put(frame, timeout=0.2)
                return
            except queue.Full:
                continue
        self.stats.add("frames_unprocessed")  # read, but the session stopped before it was queued

    def _end(self, item: End) -> None:
        """Queue the end marker behind the frames still waiting (unless the session already stopped)."""
        while not self.stop.is_set():
            try:
                self.frames.put(item, timeout=0.2)
                return
            except queue.Full:
                continue
