"""One frame through the receiver: preprocessing -> equalizer -> sync and decoding.

:class:`FrameDecoder` only wires the stages; the daemon and ``occ-rx --replay``
drive it frame by frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from receiver.decoder import DecodeConfig, PacketDecoder
from receiver.equalizers import Equalizer, make_equalizer, model_topology, models
from receiver.equalizers.calibration import ExposureCalibrator
from receiver.phy.link import LinkParams
from receiver.frontend.preprocess import PreprocessConfig, Preprocessor
from receiver.types import Frame, Packet, SceneInfo

log = logging.getLogger("occ-rx.pipeline")


@dataclass
class FrameResult:
    packets: list[Packet] = field(default_factory=list)
    candidates: int = 0
    rejected: int = 0
    warnings: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    col0: int | None = None  # first ROI column (frame coordinates)
    lit: tuple[int, int] | None = None  # lit rows [start, stop)
    exposure_us: float | None = None  # exposure the frame was decoded with
    model: str | None = None  # model file used, if any
    calibration: dict | None = None  # the self-calibration's current estimate, when enabled


class FrameDecoder:
    """Decodes frames of one scene.

    Args:
        scene: how the camera made the frames (link timing, gamma, ...).
        equalizer: a name of ``receiver.equalizers.EQUALIZERS`` (``cae``, the default, ``cae2``, ``mlse``,
            ...), or an equalizer instance, used for every frame as it is (``model`` and
            ``equalizer_options`` then do not apply).
        model: path of an ONNX model; overrides the automatic choice.
        threads: onnxruntime intra-op threads.
        models_dir: where to look for shipped models (default: the package's ``models/``).
        calibrate_every: measure the true exposure and chip period from every N-th frame
            (0: off) and decode with the tracked estimate once it is confident.
    """

    MAX_CACHED = 8  # equalizers / decoders kept for different link timings

    def __init__(
        self,
        scene: SceneInfo,
        equalizer: str | Equalizer = "cae",
        model: str | Path | None = None,
        threads: int = 1,
        models_dir: str | Path | None = None,
        decode_config: DecodeConfig | None = None,
        preprocess_config: PreprocessConfig | None = None,
        equalizer_options: dict | None = None,
        calibrate_every: int = 0,
    ):
        self.scene = scene
        #: the equalizer instance given, if one was (else None: built by name, per model and link)
        self.equalizer: Equalizer | None = None if isinstance(equalizer, str) else equalizer
        self.equalizer_name = equalizer if isinstance(equalizer, str) else equalizer.name
        self.topology = model_topology(equalizer) if isinstance(equalizer, str) else None
        self.model_path = Path(model) if model else None
        self.threads = int(threads)
        self.models_dir = models_dir
        self.decode_config = decode_config or DecodeConfig()
        self.preprocessor = Preprocessor(scene, preprocess_config)
        self.equalizer_options = equalizer_options or {}
        self._equalizers: dict[object, Equalizer] = {}
        self._chosen: dict[LinkParams, Path] = {}  # the model chosen for each link timing seen
        self._decoders: dict[LinkParams, PacketDecoder] = {}
        self._warned: set[str] = set()
        self.model_warning: str | None = None
        self.calibrate_every = max(0, int(calibrate_every))
        self._calibrator: ExposureCalibrator | None = None
        self.equalizer_for(scene.link)  # load and check the model now, not at the first frame

    # -- stage construction, cached per exposure -----------------------------
    def equalizer_for(self, link: LinkParams) -> tuple[Equalizer, Path | None]:
        """The equalizer this decoder uses for frames of ``link`` (built and cached on first use) and the
        model file it runs, if any."""
        if self.equalizer is not None:
            return self.equalizer, None
        if self.topology is None:
            key = self.equalizer_name
            if key not in self._equalizers:
                self._equalizers[key] = make_equalizer(self.equalizer_name, **self.equalizer_options)
            return self._equalizers[key], None
        if self.model_path is not None:
            path = self.model_path
        elif link in self._chosen:
            path = self._chosen[link]
        else:
            info, warning = models.choose_model(link, topology=self.topology, models_dir=self.models_dir)
            path = Path(info.path)
            if len(self._chosen) >= self.MAX_CACHED:
                self._chosen.clear()
            self._chosen[link] = path
            if warning and warning not in self._warned:
                self._warned.add(warning)
                self.model_warning = warning
                log.warning("%s", warning)
        if path not in self._equalizers:
            if len(self._equalizers) >= self.MAX_CACHED:
                self._equalizers.clear()
            model = models.load_onnx(path, threads=self.threads)
            self._equalizers[path] = make_equalizer(self.equalizer_name, model=model, **self.equalizer_options)
            log.info("equalizer %s with model %s", self.equalizer_name, path.name)
        return self._equalizers[path], path

    def _decoder_for(self, link: LinkParams) -> PacketDecoder:
        dec = self._decoders.get(link)
        if dec is None:
            if len(self._decoders) >= self.MAX_CACHED:
                self._decoders.clear()
            dec = self._decoders[link] = PacketDecoder(link, self.scene.framing, self.decode_config)
        return dec

    def link_for(self, frame: Frame) -> LinkParams:
        if frame.exposure_us and frame.exposure_us > 0 and frame.exposure_us != self.scene.link.exposure_us:
            return replace(self.scene.link, exposure_us=float(frame.exposure_us))
        return self.scene.link

    def _calibrated(self, roi, link: LinkParams) -> tuple[LinkParams, dict | None]:
        """Update the self-calibration (every N-th frame) and the link to decode with."""
        cal = self._calibrator
        if cal is None or abs(cal.declared.exposure_us - link.exposure_us) > 0.01 * link.exposure_us:
            cal = self._calibrator = ExposureCalibrator(link, every=self.calibrate_every)
        est = cal.update(roi)
        for w in est.warnings:
            log.debug("%s", w)
        if cal.frames and est.confidence >= 0.5 and abs(est.exposure_us / link.exposure_us - 1) <= 0.3:
            # round so that a slowly moving estimate does not make a new decoder every frame
            e = round(est.exposure_us * 2) / 2
            sym = round(est.symbol_us, 3)
            if abs(e - link.exposure_us) > 0.01 * link.exposure_us or abs(sym / link.symbol_us - 1) > 2e-4:
                link = LinkParams(link.row_period_us, e, sym)
        return link, est.to_dict()

    # -- one frame ------------------------------------------------------------
    def decode(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        link = self.link_for(frame)
        pre = self.preprocessor.process(frame, link)
        t1 = time.perf_counter()
        result = FrameResult(warnings=list(pre.warnings), col0=pre.col0, lit=pre.lit, exposure_us=link.exposure_us)
        if pre.roi is None:
            result.timings_ms = {"preprocess": 1e3 * (t1 - t0)}
            return result
        if self.calibrate_every:
            link, result.calibration = self._calibrated(pre.roi, link)
            pre.roi.link = link
            result.exposure_us = link.exposure_us
        equalizer, path = self.equalizer_for(link)
        result.model = path.name if path else None
        eq = equalizer.equalize(pre.roi)
        t2 = time.perf_counter()
        result.warnings += eq.warnings
        dec = self._decoder_for(link).decode(eq, pre.roi.row0, frame.index, frame.timestamp_ns, lit=pre.roi.lit)
        t3 = time.perf_counter()
        result.packets = dec.packets
        result.candidates = dec.candidates
        result.rejected = dec.rejected
        result.timings_ms = {
            "preprocess": 1e3 * (t1 - t0),
            "equalize": 1e3 * (t2 - t1),
            "decode": 1e3 * (t3 - t2),
        }
        return result
