"""The daemon's stages built from the settings: the frame source and the frame decoder.

The daemon takes both as factories (tests inject stand-ins); these are the real ones.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Callable, Protocol

from receiver.io.cameras.base import Camera
from receiver.phy.link import LinkParams
from receiver.pipeline import FrameResult
from receiver.service.config import ConfigError, Settings, camera_mode, framing_from, link_from, scene_overrides
from receiver.types import Frame, SceneInfo

log = logging.getLogger("occ-rx")


class Decoder(Protocol):
    """What the daemon needs of a decoder (:class:`receiver.pipeline.FrameDecoder` is one)."""

    def decode(self, frame: Frame) -> FrameResult: ...


DecoderFactory = Callable[[SceneInfo, Settings], Decoder]
CameraFactory = Callable[[Settings], Camera]


def live_scene(s: Settings) -> SceneInfo:
    base = SceneInfo(width=s.width, height=s.height, fps=s.fps)
    scene = replace(base, link=link_from(s, LinkParams()), framing=framing_from(s, base.framing),
                    **scene_overrides(s))
    mode = camera_mode(s)
    if mode is not None:  # the sensor applies whole exposure steps: expect what it will apply
        applied = mode.quantize_exposure(scene.link.exposure_us)
        log.info("camera %s: row period %.4f us, exposure %g us requested, %g us applied (steps of %.3f us)",
                 mode.name, scene.link.row_period_us, scene.link.exposure_us, applied, mode.exposure_step_us)
        scene = replace(scene, link=scene.link.with_exposure(applied))
    return scene


def adjust_scene(s: Settings) -> Callable[[SceneInfo], SceneInfo]:
    """Command-line/config overrides applied to a capture's declared scene."""

    def adjust(scene: SceneInfo) -> SceneInfo:
        return replace(scene, link=link_from(s, scene.link), framing=framing_from(s, scene.framing),
                       **scene_overrides(s))

    return adjust


def default_camera_factory(s: Settings) -> Camera:
    if s.replay:
        from receiver.io.cameras.replay import ReplayCamera

        return ReplayCamera(s.replay, pace=s.pace, adjust=adjust_scene(s))
    scene = live_scene(s)
    if s.camera == "picamera2":
        from receiver.io.cameras.picamera2_backend import Picamera2Camera

        return Picamera2Camera(scene, gain=s.gain, camera_num=s.camera_num, stream=s.picamera2_stream,
                               raw_format=s.raw_format)
    if s.camera == "v4l2":
        from receiver.io.cameras.v4l2 import V4l2Camera

        return V4l2Camera(scene, device=s.device, fourcc=s.fourcc)
    raise ConfigError(f"unknown camera backend {s.camera!r}")


def check_model_fits(equalizer: str, model: str | None) -> None:
    """``--model`` must be a model the chosen equalizer runs (a settings error at start, not per frame)."""
    if not model:
        return
    from receiver.equalizers import model_topology
    from receiver.equalizers.models import ModelError, read_info

    try:
        wanted = model_topology(equalizer)
    except ValueError as e:
        raise ConfigError(f"--equalizer: {e}") from None
    if wanted is None:
        raise ConfigError(f"--model {model}: the {equalizer!r} equalizer uses no model; drop --model or choose "
                          f"a model-based equalizer")
    try:
        info = read_info(model)
    except (ModelError, OSError, ValueError) as e:
        raise ConfigError(f"cannot build the decoder: --model {model}: {e}") from None
    if (info.topology == "mlp") != (wanted == "mlp"):
        raise ConfigError(f"--model {model}: a {info.topology} model, which the {equalizer!r} equalizer cannot "
                          f"run (it needs a {wanted} model)")


def default_decoder_factory(scene: SceneInfo, s: Settings) -> Decoder:
    from receiver.decoder import DecodeConfig
    from receiver.pipeline import FrameDecoder

    equalizer = s.equalizer
    if equalizer == "auto" and s.model:  # a model given: the equalizer that runs it (auto chooses none)
        from receiver.equalizers.models import ModelError, read_info

        try:
            equalizer = "mlp" if read_info(s.model).topology == "mlp" else "cae"
        except (ModelError, OSError, ValueError) as e:
            raise ConfigError(f"cannot build the decoder: --model {s.model}: {e}") from None
    check_model_fits(equalizer, s.model)
    decode = DecodeConfig(sync_threshold=s.sync_threshold, min_bit_margin=s.min_bit_margin,
                          max_violations=s.max_violations)
    # a live camera (or a paced replay, which stands for one) never waits for a calibration measurement;
    # a plain replay measures in line, so that its output does not depend on timing
    live = not s.replay or s.pace
    from receiver.frontend.activity import ActivityConfig
    from receiver.frontend.binning import BinningConfig
    from receiver.frontend.planes import PlaneConfig
    from receiver.frontend.preprocess import PreprocessConfig

    activity = ActivityConfig(enabled=s.min_activity > 0, threshold=s.min_activity)
    binning = BinningConfig(enabled=s.max_bin > 1, max_factor=s.max_bin)
    return FrameDecoder(scene, equalizer=equalizer, model=s.model, threads=s.threads, decode_config=decode,
                        preprocess_config=PreprocessConfig(activity=activity, binning=binning,
                                                           planes=PlaneConfig(enabled=not s.keep_channel)),
                        calibrate_every=s.calibrate_every, calibrate_in_background=live,
                        prime_frames=s.prime_frames)
