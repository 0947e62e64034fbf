"""Which colour plane carries the signal: the configured one, or another where it clips.

An LED reaches the three planes of a colour sensor with different strengths (the other camera model's
white LED gives red and blue 55 % and 70 % of green's light; a coloured LED differs more).  A source
bright enough to drive the configured plane to full scale has lost its waveform there: a saturated
pixel says only that the light was at least full scale, and the equalizers model a row as the linear
mean of the LED's light over its exposure.  On the other camera model (benchmarks/other_camera.py
``--peak 3``: the source's brightest pixel at three times full scale) the green plane clipped in
60-99 % of the source's rows, 4 of 39 captures decoded and 36 false packets were published; read from
the plane that clips least (red), with ``mlse`` reading the rows still clipped there as lower bounds
(receiver/equalizers/mlse.py), all 39 decode (docs/other_camera.md, finding 14).

So while the plane in use has more than ``max_saturated`` of the source's rows clipped (half their
columns at full scale: :func:`clipped_rows`), the preprocessor reads the same pixels of the frame's
other planes (on the first such frame, then every ``every`` frames; a move takes effect on the frame
that found it) and moves to the brightest of those with at most ``clean`` (the most light, so the best
SNR, where one does not clip), or, where every plane clips, to the one that clips least (at most
``all_clip_ratio`` of the share of the one in use: a plane that clips less loses less of the
waveform).  It goes back to the configured plane once that plane has under ``back_below`` of its rows
clipped (the light dimmed, the exposure was shortened) and is not ``brighter`` times dimmer than the
brightest plane that does not clip, checked every ``back_every`` frames.

The same look (on the first frame, then every ``back_every`` frames) moves to a plane that does not clip
and carries ``brighter`` times the light of the one in use: a coloured LED, whose light the configured
plane barely sees (a red LED gives a Bayer sensor's green sites about a sixth of what the red ones get;
on the other camera model at 12 dB, IMX219 760 us, green lost 30 of 89 packets and published 15 with
wrong bits, red none).  A white LED, whose red and blue are a half to two thirds of green, stays on green.  The frame
must hold all three planes (a replay of colour frames, a camera backend that hands over its colour
buffer); a single plane has nothing to move to.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from receiver.types import PLANES, plane_index

__all__ = ["PLANES", "PlaneChoice", "PlaneConfig", "PlaneReading", "clipped_counts", "clipped_rows", "clipped_share",
           "clipping", "plane_index"]


@dataclass(frozen=True)
class PlaneConfig:
    enabled: bool = True
    max_saturated: float = 0.02  # share of the source's rows clipped over which another plane is sought
    clean: float = 0.005  # a plane with at most this share of its rows clipped does not clip
    back_below: float = 0.001  # the configured plane's share under which it is taken back
    every: int = 5  # frames between two looks at the other planes while the plane in use clips
    back_every: int = 30  # frames between two looks at the configured plane while another is in use
    all_clip_ratio: float = 0.8  # where every plane clips: another is taken when its share is at most this of the one's in use
    brighter: float = 2.0  # a plane that does not clip is taken where it has this many times the light of the one in use


@dataclass(frozen=True)
class PlaneReading:
    """One look at the planes over the source: each plane's share of clipped rows (:func:`clipped_rows`) and its
    mean light."""

    saturated: dict[str, float]
    light: dict[str, float]


CENSOR_SHARE = 0.5  # a row with this share of its columns at full scale reads a lower bound on its light (mlse)
# the share that makes a row count towards moving to another plane: an over-exposed source clips whole rows, and at
# 0-2 dB noise puts half the columns of more than 2 % of a bright source's rows at full scale: with half the columns
# as the plane's rule too (until session 16) the receiver moved to a dimmer plane there, and mlse lost 541 of
# 1,620 data bits at occ-sim's 85 us, 0 dB (0 on the configured plane)
PLANE_SHARE = 0.75


def clipped_counts(pixels: np.ndarray, level: float) -> np.ndarray | None:
    """Per row of ``pixels`` (rows, columns; linear light), how many of its columns are at or over ``level``; None
    where no pixel is."""
    if pixels.size == 0:
        return None
    over = pixels >= level
    if not over.any():
        return None
    # OpenCV's row sum: a sixth of numpy's count along an axis on 1,000 x 16 pixels
    return cv2.reduce(np.ascontiguousarray(over).view(np.uint8), 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S)[:, 0]


def clipping(counts: np.ndarray | None, columns: int, share: float = CENSOR_SHARE) -> np.ndarray | None:
    """The rows whose :func:`clipped_counts` reach ``share`` of their ``columns``; None where none does.  An
    over-exposed source clips whole rows (its light is common to its columns); noise over a bright source's
    peaks reaches full scale in scattered pixels (occ-sim at 6 dB: 1.9 % of the pixels), which costs the
    decisions nothing, and moving to a plane with a third of the light would."""
    if counts is None:
        return None
    rows = counts >= share * columns
    return rows if rows.any() else None


def clipped_share(counts: np.ndarray | None, columns: int, share: float = PLANE_SHARE) -> float:
    """The share of the rows that clip (:func:`clipping`; by default the plane choice's rule)."""
    rows = clipping(counts, columns, share)
    return 0.0 if rows is None else float(np.count_nonzero(rows)) / rows.size


def clipped_rows(pixels: np.ndarray, level: float, share: float = PLANE_SHARE) -> float:
    """The share of the rows of ``pixels`` (rows, columns; linear light) that clip (:func:`clipping`; by default
    the plane choice's rule)."""
    return clipped_share(clipped_counts(pixels, level), pixels.shape[1] if pixels.ndim == 2 else 0, share)


class PlaneChoice:
    """The plane in use (``current``) and when to look at the others."""

    def __init__(self, configured: str, config: PlaneConfig | None = None):
        self.config = config or PlaneConfig()
        self.configured = configured
        self.current = configured
        self._age = self.config.back_every  # frames since the last look (the first frame is looked at at once)
        self.last: PlaneReading | None = None  # the last look, for the log
        self.reason = ""  # why the last move: "clips" (the plane left clipped), "light" (another is brighter), "back"

    def active(self, image: np.ndarray) -> bool:
        """Whether a choice exists for this frame: colour planes, and a single colour configured."""
        return (self.config.enabled and self.configured in PLANES and image.ndim == 3
                and image.shape[2] in (3, 4))

    def due(self, saturated: float) -> bool:
        """Whether to look at the planes now, from the plane in use's share of clipped rows in this frame."""
        cfg = self.config
        self._age += 1
        if saturated > cfg.max_saturated:
            return self._age >= cfg.every
        return self._age >= cfg.back_every

    def read(self, image: np.ndarray, colours: str, rows: slice, cols: slice, linearize,
             level: float) -> PlaneReading:
        """Each plane's share of clipped rows (:func:`clipped_rows`) and mean light over the pixels ``rows`` x
        ``cols`` of ``image``."""
        sat, light = {}, {}
        for name in PLANES:
            px = linearize(image[rows, cols, plane_index(colours, name)])
            sat[name] = clipped_rows(px, level)
            light[name] = float(cv2.mean(px)[0]) if px.size else 0.0
        return PlaneReading(sat, light)

    def choose(self, reading: PlaneReading) -> str | None:
        """The plane to use from the next frame on, after a look; None: the one in use stays."""
        cfg = self.config
        self._age = 0
        self.last = reading
        sat, light = reading.saturated, reading.light
        clean = [p for p in PLANES if sat[p] <= cfg.clean]
        if sat[self.current] > cfg.max_saturated:  # the plane in use clips
            if clean:
                return self._move(max(clean, key=lambda p: light[p]), "clips")
            best = min(PLANES, key=lambda p: sat[p])
            if sat[best] <= cfg.all_clip_ratio * sat[self.current]:  # every plane clips: the one that clips least,
                return self._move(best, "clips")  # if clearly less (a plane that clips less loses less of the waveform)
            return None
        bright = max(clean, key=lambda p: light[p]) if clean else self.current
        if (self.current != self.configured and sat[self.configured] < cfg.back_below
                and cfg.brighter * light[self.configured] > light[bright]):
            return self._move(self.configured, "back")  # it no longer clips, and is not far dimmer than the brightest
        if light[bright] >= cfg.brighter * light[self.current]:  # a coloured LED: another plane has far more light
            return self._move(bright, "light")
        return None

    def _move(self, name: str, why: str) -> str | None:
        if name == self.current:
            return None
        self.current, self.reason = name, why
        return name
