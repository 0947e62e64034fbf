"""Captures from benchmarks/other_camera.py (a camera model that is not occ-sim), decoded frame by frame
and scored against their truth: the one helper of the tests that pin its findings."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from benchmarks.other_camera import OtherCamera
from receiver.io.capture import open_capture
from receiver.phy.framing import Framing
from receiver.phy.sensors import SENSORS
from receiver.pipeline import FrameDecoder, FrameResult
from receiver.tools.scoring import Score, score_packets
from receiver.types import SceneInfo


def decode_other_camera(tmp_path: Path, camera: str, exposure_us: float, seed: int, frames: int,
                        decoder: Callable[[SceneInfo], FrameDecoder] | None = None, snr_db: float = 20.0,
                        framing: Framing | None = None, from_frame: int = 0, prime: int = 0,
                        **scene) -> tuple[Score, OtherCamera, FrameResult]:
    """Render ``frames`` frames of the camera table entry ``camera`` at ``exposure_us`` into ``tmp_path``
    (``scene``: OtherCamera's scene options), decode them with ``decoder(scene)`` (default: the default
    path, ``auto`` with self-calibration every 30 frames) and score them (the frames from ``from_frame``
    on); also the camera and the last frame's result.  ``prime``: the first N frames are held and given to
    ``FrameDecoder.prime`` first, as the daemon does with a stream's start (``--prime-frames``)."""
    mode = SENSORS[camera]
    cam = OtherCamera(mode.row_period_us, exposure_us, mode.exposure_step_us, snr_db,
                      framing or Framing(data_bits=18), seed=seed, **scene)
    cam.write(tmp_path, frames, camera)
    cap = open_capture(tmp_path)
    dec = decoder(cap.scene) if decoder else FrameDecoder(cap.scene, equalizer="auto", calibrate_every=30)
    packets = []
    frames = list(cap)
    if prime:
        dec.prime(frames[:prime])
    for fr in frames:
        res = dec.decode(fr)
        packets += [p.to_dict() for p in res.packets]
    truth = json.loads((tmp_path / "truth.json").read_text())
    want = [t for t in truth["packets"] if t["frame"] >= from_frame]
    got = [p for p in packets if p["frame"] >= from_frame]
    return score_packets(want, got, 10.0, set(truth["payloads"])), cam, res
