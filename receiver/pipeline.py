"""One frame through the receiver: preprocessing -> equalizer -> sync and decoding.

:class:`FrameDecoder` only wires the stages; the daemon and ``occ-rx --replay``
drive it frame by frame.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from receiver.decoder import DecodeConfig, PacketDecoder
from receiver.equalizers import Equalizer, make_equalizer, model_topology, models
from receiver.equalizers.calibration import BackgroundCalibration, ExposureCalibrator
from receiver.phy.exposure import manchester_null, off_null_exposures
from receiver.phy.link import LinkParams
from receiver.frontend.preprocess import PreprocessConfig, Preprocessor
from receiver.types import Frame, Packet, RoiSignal, SceneInfo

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
    equalizer: str | None = None  # the equalizer that ran (for auto: its choice)
    snr_db: float | None = None  # the scene's SNR as measured from the frames (auto, or a validation check)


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
        calibrate_in_background: measure on a worker thread (``BackgroundCalibration``), so that a
            live camera's frames never wait for a measurement; replay leaves it off (its output
            then does not depend on timing).
    """

    MAX_CACHED = 8  # equalizers / decoders kept for different link timings
    CAL_WARMUP = 3  # the self-calibration measures the first frames, then every calibrate_every-th

    def __init__(
        self,
        scene: SceneInfo,
        equalizer: str | Equalizer = "auto",
        model: str | Path | None = None,
        threads: int = 1,
        models_dir: str | Path | None = None,
        decode_config: DecodeConfig | None = None,
        preprocess_config: PreprocessConfig | None = None,
        equalizer_options: dict | None = None,
        calibrate_every: int = 0,
        validation=None,
        calibrate_in_background: bool = False,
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
        self._chosen: dict[tuple[LinkParams, str], Path] = {}  # the model chosen for each link timing seen
        self._decoders: dict[LinkParams, PacketDecoder] = {}
        self._warned: set[str] = set()
        self.model_warning: str | None = None
        self.calibrate_every = max(0, int(calibrate_every))
        self._calibrator: ExposureCalibrator | BackgroundCalibration | None = None
        self.calibrate_in_background = bool(calibrate_in_background)
        # auto's choice (or, for a named equalizer, the check that it runs where it was validated)
        self._auto = _AutoState(self, validation, models_dir) if self.equalizer is None else None
        if self.equalizer_name != "auto":
            self.equalizer_for(scene.link)  # load and check the model now, not at the first frame

    # -- stage construction, cached per exposure -----------------------------
    def equalizer_for(self, link: LinkParams, name: str | None = None) -> tuple[Equalizer, Path | None]:
        """The equalizer this decoder uses for frames of ``link`` (built and cached on first use) and the
        model file it runs, if any; ``name``: another equalizer than the decoder's own (auto's choice)."""
        if self.equalizer is not None:
            return self.equalizer, None
        name = name or self.equalizer_name
        topology = model_topology(name)
        if topology is None:
            if name not in self._equalizers:
                self._equalizers[name] = make_equalizer(name, **self.equalizer_options)
            return self._equalizers[name], None
        if self.model_path is not None:
            path = self.model_path
        elif (link, topology) in self._chosen:
            path = self._chosen[(link, topology)]
        else:
            info, warning = models.choose_model(link, topology=topology, models_dir=self.models_dir)
            path = Path(info.path)
            if len(self._chosen) >= self.MAX_CACHED:
                self._chosen.clear()
            self._chosen[(link, topology)] = path
            if self.equalizer_name != "auto":  # auto's own log says what it chose and why
                null = manchester_null(link.esr)
                if null is not None:
                    lo, hi = off_null_exposures(link.exposure_us, link.symbol_us)
                    note = (f"exposure {link.exposure_us:g} us is {null} whole Manchester bits (ESR {link.esr:.2f}): "
                            f"rows see only differences of bits {null} apart, where the networks are weakest "
                            f"(docs/training.md); {lo:.0f} or {hi:.0f} us avoids it, or use --equalizer mlse or auto")
                    warning = f"{warning}; {note}" if warning else note
                if warning and warning not in self._warned:
                    self._warned.add(warning)
                    self.model_warning = warning
                    log.warning("%s", warning)
        if (name, path) not in self._equalizers:
            if len(self._equalizers) >= self.MAX_CACHED:
                self._equalizers.clear()
            model = models.load_onnx(path, threads=self.threads)
            self._equalizers[(name, path)] = make_equalizer(name, model=model, **self.equalizer_options)
            log.info("equalizer %s with model %s", name, path.name)
        return self._equalizers[(name, path)], path

    def warm_up(self) -> list[str]:
        """Build every equalizer this decoder may use for its scene's link (``auto``: each one its
        validation table can choose there) and run each model-based one once on a dummy ROI of the
        scene's height, so that neither the onnxruntime session nor its first inference falls on a
        frame.  Outputs do not change: those equalizers keep no state between ROIs (only a window
        layout cache keyed by the ROI's height); the preprocessor, auto's SNR and the calibration
        are not touched, nor is an equalizer instance given to the constructor.  Returns the
        equalizers built."""
        link = self.scene.link
        self._decoder_for(link)
        if self.equalizer is not None:
            return [self.equalizer_name]
        table = self._auto.table if self._auto is not None else None
        names = table.possible(link) if self.equalizer_name == "auto" and table is not None else [self.equalizer_name]
        names = [n for n in names if n != "auto"]
        dummy = np.random.default_rng(0).random((self.scene.height, self.preprocessor.config.columns),
                                                dtype=np.float32)
        for name in names:
            equalizer, _ = self.equalizer_for(link, name)
            if model_topology(name) is not None:
                equalizer.equalize(RoiSignal(dummy, row0=0, link=link))
        return names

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
            cal = ExposureCalibrator(link, every=self.calibrate_every, warmup=self.CAL_WARMUP)
            if self.calibrate_in_background:
                cal = BackgroundCalibration(cal)
            self._calibrator = cal
        est = cal.update(roi)
        for w in est.warnings:
            log.debug("%s", w)
        if cal.frames and est.confidence >= 0.5 and abs(est.exposure_us / link.exposure_us - 1) <= 0.3:
            # round so that a slowly moving estimate does not make a new decoder every frame
            e = round(est.exposure_us * 2) / 2
            sym = round(est.symbol_us, 3)
            if manchester_null(e / link.symbol_us) is not None:
                # whole bits: the fitted chip period comes out 0.1-0.4 % long there (docs/other_camera.md,
                # on occ-sim too), 1-4 rows of drift over a frame, far more than a transmitter clock's error
                sym = link.symbol_us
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
        if self._auto is not None:
            name, result.snr_db = self._auto.equalizer(pre.roi, link)
        else:
            name = self.equalizer_name
        equalizer, path = self.equalizer_for(link, name)
        result.model = path.name if path else None
        result.equalizer = name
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


class _AutoState:
    """``auto``'s per-scene choice (and, for a named equalizer, the check that it is used where it was
    validated): the SNR measured every ``SNR_EVERY`` frames and smoothed, the choice re-made when the
    link or the SNR moves, logged when it changes; a named equalizer outside its validated range is a
    warning."""

    # The SNR is read from every SNR_EVERY-th frame (and from each frame until a first reading), and
    # smoothed with a memory of SNR_MEMORY per frame: a reading k frames after the last one weighs
    # 1 - SNR_MEMORY**k, so the smoothing follows a changed scene as fast as a reading of every frame
    # would.  Reading one frame in four costs a quarter of the estimate (docs/speed.md).
    SNR_EVERY = 4
    SNR_MEMORY = 0.8

    def __init__(self, owner: "FrameDecoder", validation, models_dir):
        from receiver.equalizers.auto import ValidationError, ValidationTable

        self.owner = owner
        self.table = None
        if isinstance(validation, ValidationTable):
            self.table = validation
        elif validation is not None:
            self.table = ValidationTable.load(validation)
        else:
            try:
                self.table = ValidationTable.shipped(models_dir)
            except ValidationError as e:
                if owner.equalizer_name == "auto":
                    raise
                log.debug("%s", e)
        self.snr: float | None = None
        self._since_snr = 0  # frames since the last SNR reading
        self.current: str | None = None
        self._key: tuple[LinkParams, float | None] | None = None
        self._warned: set = set()

    def _measure(self, roi) -> float | None:
        from receiver.frontend.snr import estimate_snr_db

        self._since_snr += 1
        if self.snr is not None and self._since_snr < self.SNR_EVERY:
            return self.snr
        s = estimate_snr_db(roi)
        if s is not None:
            keep = self.SNR_MEMORY ** self._since_snr
            self.snr = s if self.snr is None else keep * self.snr + (1.0 - keep) * s
            self._since_snr = 0
        return self.snr

    def equalizer(self, roi, link: LinkParams) -> tuple[str, float | None]:
        name = self.owner.equalizer_name
        if self.table is None or (name != "auto" and name not in self.table.points):
            return name, None
        snr = self._measure(roi)
        key = (link, None if snr is None else round(snr * 2) / 2)
        if key == self._key and self.current is not None:
            return self.current, snr
        self._key = key
        if name == "auto":
            choice = self.table.choose(link, snr, current=self.current)
            if choice.name != self.current:
                (log.info if choice.validated else log.warning)(
                    "auto: %s%s", f"{self.current} -> " if self.current else "", choice.reason)
                self.current = choice.name
            return self.current, snr
        ok, why = self.table.covers(name, link, snr)
        state = (link, ok)
        if not ok and state not in self._warned:
            self._warned.add(state)
            log.warning("equalizer %s at ESR %.2f, %.2f rows per chip, SNR %s: outside its validated range "
                        "(%s; %s)", name, link.esr, link.rows_per_chip,
                        "unknown" if snr is None else f"{snr:.1f} dB", why, self.table.source)
        self.current = name
        return name, snr
