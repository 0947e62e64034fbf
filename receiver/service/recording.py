"""``--record DIR``: what the camera saw, written as a capture directory that replays.

The directory is checked before the first frame (:func:`recording_directory`): a directory
that holds a recording already gets a new name (``-1``, ``-2``, ...), any other non-empty one is
refused unless ``--record-force``, and a test file is written, fsynced and removed, so a
read-only or full file system is a settings error at start, not an error per frame.  While
recording, a failed write is counted (``record_errors``) and logged rate-limited; after
:data:`MAX_FAILURES` failures in a row recording stops with one line and decoding goes on.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from receiver import __version__
from receiver.io.capture import CAPTURE_JSON, CaptureWriter
from receiver.service.config import ROI_COLUMNS, ConfigError
from receiver.service.ratelimit import WarningLimiter
from receiver.service.stats import Stats
from receiver.types import Frame, SceneInfo

log = logging.getLogger("occ-rx")

MAX_FAILURES = 10  # failed frame writes in a row after which recording stops


def brightest_band(image: np.ndarray, scene: SceneInfo, band: int = ROI_COLUMNS) -> int:
    """First column of the ``band``-column window with the most light (the source's columns)."""
    img = np.asarray(image)
    if img.ndim == 3:
        plane = {"red": 0, "green": 1, "blue": 2}.get(scene.channel, 1)
        img = img[..., plane]
    prof = np.nan_to_num(img.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0).mean(axis=0)
    band = max(1, min(band, prof.size))
    sums = np.convolve(prof, np.ones(band), mode="valid")
    return int(np.argmax(sums))


def probe_directory(path: Path) -> None:
    """Create ``path`` and write, fsync and remove a test file there; ConfigError naming why not."""
    probe = path / ".occ-rx-probe"
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, b"\0" * 65536)  # about one recorded frame: a full disk shows here
            os.fsync(fd)
        finally:
            os.close(fd)
        os.unlink(probe)
    except OSError as e:
        try:
            probe.unlink()
        except OSError:
            pass
        raise ConfigError(f"--record {path}: cannot write there: {e.strerror or e}") from None


def recording_directory(template: str, replay: str | None = None, force: bool = False) -> Path:
    """Where ``--record TEMPLATE`` writes: ``strftime`` codes expanded (``rec-%Y%m%d-%H%M%S``).

    An existing recording is never overwritten (``-1``, ``-2``, ... is appended instead); a
    directory holding anything else is refused unless ``force``.  The directory is probed.
    """
    path = Path(time.strftime(template))
    if replay is not None and path.resolve() == Path(replay).resolve():
        raise ConfigError(f"--record {template}: cannot record into the capture being replayed")
    base, n = path, 0
    while (path / CAPTURE_JSON).exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    if n:
        log.info("%s holds a recording already; recording into %s", base, path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--record {path}: exists and is not a directory")
    if path.is_dir() and not force and any(path.iterdir()):
        raise ConfigError(f"--record {path}: the directory is not empty (files there could be overwritten); "
                          f"choose an empty or new directory, or pass --record-force")
    probe_directory(path)
    return path


class Recorder:
    """Writes the recorded frames, the source's columns only.

    The columns are chosen on the first recorded frame (``columns`` wide, centred on the
    decoder's 16 ROI columns, or on the brightest 16-column band when it reports none) and kept
    for the whole recording; ``crop_x`` in capture.json says where they sit.  ``columns=0``
    keeps whole frames.
    """

    def __init__(self, directory: Path, columns: int, fmt: str, stats: Stats, limiter: WarningLimiter) -> None:
        self.directory = Path(directory)
        self.columns = int(columns)
        self.fmt = fmt
        self.stats = stats
        self.limiter = limiter
        self.writer: CaptureWriter | None = None
        self.x0 = 0
        self.x1 = 0
        self.written = 0
        self.failures_in_row = 0
        self.stopped = False

    def _open(self, frame: Frame, scene: SceneInfo, col0: int | None) -> CaptureWriter:
        h, w = frame.image.shape[:2]
        if self.columns and self.columns < w:
            first = col0 if col0 is not None else brightest_band(frame.rgb(), scene)
            centre = int(first) + ROI_COLUMNS // 2
            self.x0 = int(min(max(0, centre - self.columns // 2), w - self.columns))
            self.x1 = self.x0 + self.columns
        else:
            self.x0, self.x1 = 0, w
        rec_scene = replace(scene, width=self.x1 - self.x0, height=h, crop_x=scene.crop_x + self.x0)
        if frame.exposure_us:
            rec_scene = replace(rec_scene, link=rec_scene.link.with_exposure(frame.exposure_us))
        writer = CaptureWriter(self.directory, rec_scene, fmt=self.fmt,
                               extra={"recorded_by": f"occ-rx {__version__}", "source": frame.source})
        log.info("recording columns %d..%d of %d into %s", self.x0, self.x1 - 1, w, self.directory)
        return writer

    def write(self, frame: Frame, scene: SceneInfo, col0: int | None = None,
              calibration: dict | None = None) -> None:
        """Record one frame; a failure is counted and logged, never raised."""
        if self.stopped:
            return
        try:
            if self.writer is None:
                self.writer = self._open(frame, scene, col0)
            img = replace(frame, image=frame.image[:, self.x0:self.x1]).rgb()  # a capture's colour frames are R, G, B
            if calibration:
                self.writer.extra["calibration"] = calibration  # saved with capture.json
            self.writer.write(replace(frame, image=np.ascontiguousarray(img), colours="RGB"))
        except Exception as e:  # OSError (full disk, read-only), CaptureError, cv2 errors
            self.stats.add("record_errors")
            self.failures_in_row += 1
            why = os.strerror(e.errno) if isinstance(e, OSError) and e.errno else str(e)
            if self.failures_in_row >= MAX_FAILURES:
                self.stopped = True
                log.error("recording into %s stopped after %d failed writes in a row (last: %s); %d frames "
                          "recorded; decoding goes on", self.directory, self.failures_in_row, why, self.written)
            else:
                self.limiter.warn(f"recording a frame failed: {why}", where=f"frame {frame.index}",
                                  level=logging.ERROR)
            return
        self.failures_in_row = 0
        self.written += 1
        self.stats.add("frames_recorded")

    def close(self) -> None:
        if self.writer is None:
            return
        try:
            self.writer.close()
        except OSError as e:
            self.stats.add("record_errors")
            log.error("recording into %s: capture.json could not be written at the end: %s", self.directory,
                      os.strerror(e.errno) if e.errno else e)

