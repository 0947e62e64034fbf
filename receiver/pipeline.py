"""One frame through the receiver: preprocessing -> equalizer -> sync and decoding.

:class:`FrameDecoder` only wires the stages; the daemon and ``occ-rx --replay``
drive it frame by frame.
"""

from __future__ import annotations

import copy
import functools
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import cast

import numpy as np

from receiver.decoder import DecodeConfig, DecodeResult, PacketDecoder
from receiver.equalizers import Equalizer, make_equalizer, model_topology, models, split_name
from receiver.equalizers.calibration import BackgroundCalibration, ExposureCalibrator
from receiver.phy.exposure import manchester_null, off_null_exposures
from receiver.phy.link import LinkParams
from receiver.frontend.ambient import PRIME_FRAMES
from receiver.frontend.preprocess import PreprocessConfig, Preprocessor
from receiver.second_look import SecondLook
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
    idle: bool = False  # the source shows no modulation over its noise: the frame was not decoded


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
    # at a Manchester null the fitted chip period is biased by up to 0.4 %: a reading within this of the link's
    # is taken for that bias and not used; one further off (a transmitter clocked by an RC oscillator) is tried
    NULL_SYMBOL_BIAS = 0.006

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
        prime_frames: int = PRIME_FRAMES,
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
        self._ambient_on = False  # the preprocessor takes a static pattern out of the frames (logged as it changes)
        self._flicker_on = False  # ... and the room light's mains flicker (logged as it changes)
        self._idle = False  # the source shows no modulation: frames are not decoded (logged as it changes)
        self._binned = 1  # source columns in each ROI column (logged as it changes)
        self._narrow: int | None = None  # the source lights too few of the ROI's columns for the activity check
        self._plane = self._plane_before = scene.channel  # the colour plane the ROI is read from (logged as it changes)
        self.prime_frames = max(0, int(prime_frames))  # a stream's first frames to hold for prime() (the daemon)
        self.equalizer_options = equalizer_options or {}
        self._equalizers: dict[object, Equalizer] = {}
        self._chosen: dict[tuple[LinkParams, str], Path] = {}  # the model chosen for each link timing seen
        self._decoders: dict[LinkParams, PacketDecoder] = {}
        self._warned: set[str] = set()
        self.model_warning: str | None = None
        self.calibrate_every = max(0, int(calibrate_every))
        self._calibrator: ExposureCalibrator | BackgroundCalibration | None = None
        self.calibrate_in_background = bool(calibrate_in_background)
        self._gate = CalibrationGate()
        self._prime_links: tuple[LinkParams, ...] | None = None  # while prime() runs (_decoding_links)
        self.second_look = SecondLook()  # for a two-equalizer name (cae+mlse): its counts
        self._second: dict[str, Equalizer] = {}
        # auto's choice (or, for a named equalizer, the check that it runs where it was validated)
        self._auto = _AutoState(self, validation, models_dir) if self.equalizer is None else None
        if self.equalizer_name != "auto":
            self.equalizer_for(scene.link)  # load and check the model now, not at the first frame
        # the column binning also acts where, on the source's own 16 columns, only mlse would hold, whatever the
        # SNR: mlse's cost dwarfs the binning's (receiver/frontend/binning.py)
        table = self._auto.table if self._auto is not None else None
        if self.equalizer_name == "auto" and table is not None:
            @functools.lru_cache(maxsize=64)
            def only_mlse(link: LinkParams, snr_half_db: float) -> bool:  # a table lookup costs about 74 us
                return table.choose(link, snr_half_db).name == "mlse"

            def costly(link: object, snr: float) -> bool:
                # at the links the frames are decoded with (_decoding_links), not only the declared one: a declared
                # exposure 20 % short of the true one can read as a scene a CAE holds while mlse decodes it (other
                # camera, IMX219 785 us declared 628 us)
                return any(only_mlse(lk, round(snr * 2) / 2) for lk in self._decoding_links(cast(LinkParams, link)))

            self.preprocessor.binning.costly = costly
        elif self.equalizer_name == "mlse":
            self.preprocessor.binning.costly = lambda link, snr: True

    def _decoding_links(self, declared: LinkParams) -> tuple[LinkParams, ...]:
        """The links that frames declaring ``declared`` are decoded with, as the column binning should see them.

        - Without the self-calibration: the declared link alone.
        - While :meth:`prime` looks at the held frames: the declared link, and the calibration's first reading
          of them where it is more than ``CalibrationGate.FAR`` away.
        - Otherwise: the calibration's link in use, and a proposal on trial where it is more than ``FAR`` from
          it.  A trial adopts such a proposal unless its packets say otherwise, and keeps a nearer one only if
          they say so.  Binning for a near one that was then not adopted left a CAE decoding binned frames and
          cost the other camera model two packets with a wrong bit under full flicker (docs/auto.md, Session 19).
        """
        if self._prime_links is not None and self._prime_links[0] == declared:
            return self._prime_links
        gate = self._gate
        if not self.calibrate_every or gate.declared != declared or gate.in_use is None:
            return (declared,)
        if gate.proposal is None or not gate.far(gate.proposal, gate.in_use):
            return (gate.in_use,)
        return (gate.in_use, gate.proposal)

    def _follow_links(self, before: tuple[LinkParams, ...], declared: LinkParams) -> None:
        """The column binning decides again on the next frame when the links decoded with changed (a proposal on
        trial, a trial's verdict): whether only mlse holds may have changed with them (binning.py)."""
        if self._decoding_links(declared) != before:
            self.preprocessor.binning.decide_next()

    # -- stage construction, cached per exposure -----------------------------
    def equalizer_for(self, link: LinkParams, name: str | None = None) -> tuple[Equalizer, Path | None]:
        """The equalizer this decoder uses for frames of ``link`` (built and cached on first use) and the
        model file it runs, if any; ``name``: another equalizer than the decoder's own (auto's choice)."""
        if self.equalizer is not None:
            return self.equalizer, None
        name = split_name(name or self.equalizer_name)[0]  # cae+mlse: the CAE here, mlse in the second look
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
        if cal.frames:
            link = self._measured_link(est, link)
        return link, est.to_dict()

    @staticmethod
    def _measured_link(est, link: LinkParams) -> LinkParams:
        """The link a calibration estimate measures (``link`` itself where the estimate is unsure, far off or
        within 1 % of it)."""
        if est.confidence >= 0.5 and abs(est.exposure_us / link.exposure_us - 1) <= 0.3:
            # round so that a slowly moving estimate does not make a new decoder every frame
            e = round(est.exposure_us * 2) / 2
            sym = round(est.symbol_us, 3)
            if (manchester_null(e / link.symbol_us) is not None
                    and abs(sym / link.symbol_us - 1) <= FrameDecoder.NULL_SYMBOL_BIAS):
                # whole bits: the fitted chip period comes out 0.1-0.4 % long there (docs/other_camera.md,
                # on occ-sim too), 1-4 rows of drift over a frame, more than a crystal's error; a reading
                # further off is a transmitter clock's own error (an RC oscillator's 1 %), which the trial
                # tests on the packets
                sym = link.symbol_us
            if abs(e - link.exposure_us) > 0.01 * link.exposure_us or abs(sym / link.symbol_us - 1) > 2e-4:
                return LinkParams(link.row_period_us, e, sym)
        return link

    # -- one frame ------------------------------------------------------------
    def _choose(self, pre, link: LinkParams, quiet: bool = False) -> tuple[str, float | None]:
        """auto's choice for ``link`` and the SNR it read (``quiet``: without measuring the SNR again or logging
        a change); a named equalizer as it is."""
        if self._auto is None:
            return self.equalizer_name, None
        if quiet:
            return self._auto.peek(link)
        pre.roi.link = link
        return self._auto.equalizer(pre.roi, link)

    def _equalize_and_decode(self, pre, link: LinkParams, frame: Frame, name: str, snr: float | None = None):
        """The equalizer ``name`` run over the ROI with ``link``'s timing, and the packets decoded from it
        (``snr``: the SNR the choice read, carried in the result)."""
        pre.roi.link = link
        equalizer, path = self.equalizer_for(link, name)
        eq = equalizer.equalize(pre.roi)
        t = time.perf_counter()
        decoder = self._decoder_for(link)
        dec = decoder.decode(eq, pre.roi.row0, frame.index, frame.timestamp_ns, lit=pre.roi.lit)
        second = split_name(name)[1]
        if second is not None:  # the rows of the packets the train shows missing, once more with `second`
            if second not in self._second:
                self._second[second] = make_equalizer(second)
            dec = self.second_look.fill(pre.roi, dec, self._second[second], decoder, frame.index, frame.timestamp_ns)
        # (the second look's time, equalizing included, counts as decoding)
        return _Decoded(link, name, path, snr, eq.warnings, dec, time.perf_counter() - t)

    def prime(self, frames: list[Frame]) -> int:
        """Fill the preprocessor's ambient-pattern average from a stream's first frames before they are
        decoded (receiver/frontend/ambient.py): their own decoding then has the pattern to take out, and,
        where the room light flickered in them, their averaged light profile (``Preprocessor.prime``).
        Decoding is unchanged otherwise.  Returns the frames the ambient average took.

        With the self-calibration on and ``auto`` choosing, the first held frame's exposure is measured first,
        so that the column binning the held frames start with knows the link they will be decoded with too:
        where only ``mlse`` holds at it, they are binned from the first frame on (a declared exposure 20 % short
        of the true one had kept the first frames unbinned, and lost a packet at the source's edge there)."""
        links = [self.link_for(f) for f in frames]
        self._prime_links = self._first_reading(frames[0], links[0]) if frames else None
        try:
            return self.preprocessor.prime(frames, links)
        finally:
            self._prime_links = None

    def _first_reading(self, frame: Frame, declared: LinkParams) -> tuple[LinkParams, LinkParams] | None:
        """(declared, measured) from one calibration of ``frame`` on a copy of the preprocessor, where the
        measured exposure is more than ``CalibrationGate.FAR`` from the declared one; None otherwise, or without
        the calibration or ``auto``."""
        if not self.calibrate_every or self._auto is None:
            return None
        pre = copy.deepcopy(self.preprocessor).process(frame, declared)
        if pre.roi is None:
            return None
        cal = ExposureCalibrator(declared, every=self.calibrate_every, warmup=self.CAL_WARMUP)
        measured = self._measured_link(cal.update(pre.roi), declared)
        return (declared, measured) if self._gate.far(measured, declared) else None

    def _log_plane(self, plane: str) -> None:
        look = self.preprocessor.planes.last
        shares = "" if look is None else " (rows at full scale over the source: " + ", ".join(
            f"{p} {100 * look.saturated[p]:.1f} %" for p in look.saturated) + ")"
        planes = self.preprocessor.planes
        if planes.reason == "back":
            log.info("the %s plane no longer clips over the source: decoding it again%s", plane, shares)
        elif planes.reason == "light":
            light = "" if look is None else (f" ({look.light[plane] / max(look.light[planes.configured], 1e-9):.1f} "
                                             f"times the {planes.configured} plane's light)")
            log.warning("the %s plane carries most of the source's light%s, a coloured LED: decoding it instead of "
                        "the %s plane", plane, light, planes.configured)
        else:
            log.warning("the %s plane clips over the source (too bright for this exposure and gain): decoding the "
                        "%s plane instead%s", self._plane_before, plane, shares)

    def decode(self, frame: Frame) -> FrameResult:
        t0 = time.perf_counter()
        link = self.link_for(frame)
        pre = self.preprocessor.process(frame, link)
        t1 = time.perf_counter()
        ambient = pre.ambient is not None and pre.ambient.offset is not None
        if ambient != self._ambient_on:
            self._ambient_on = ambient
            if ambient:
                assert pre.ambient is not None
                log.info("a static pattern over the source (%.0f times the power of its average's noise over %d "
                         "frames) is taken out of each frame", pre.ambient.ratio, pre.ambient.frames)
            elif pre.roi is not None:
                log.info("no static pattern over the source stands out any more: frames are used as they are")
        flicker = pre.flicker is not None
        if flicker != self._flicker_on and pre.roi is not None:
            self._flicker_on = flicker
            if pre.flicker is not None:
                log.info("the room light flickers at %.0f Hz over the source (%.0f %% of its light): taken out "
                         "of each frame", pre.flicker[0], 100 * pre.flicker[1])
            else:
                log.info("no room light flicker over the source any more")
        result = FrameResult(warnings=list(pre.warnings), col0=pre.col0, lit=pre.lit, exposure_us=link.exposure_us)
        narrow = self.preprocessor.activity.narrow if pre.roi is not None else self._narrow
        if (narrow is None) != (self._narrow is None):
            if narrow is not None:
                log.warning("the source lights only about %d of the ROI's %d columns (a small or far source): whether "
                            "it is sending cannot be measured against its noise (docs/decoding.md), so frames are not "
                            "decoded; bring it closer or enlarge its diffuser, or decode them anyway with "
                            "--min-activity 0 (a steady source may then pass a false packet now and then)", narrow,
                            pre.roi.pixels.shape[1] if pre.roi is not None else 16)
            else:
                log.info("the source lights enough of the ROI's columns again to tell whether it is sending")
        self._narrow = narrow
        if pre.roi is not None and pre.sending == self._idle:
            self._idle = not pre.sending
            if self._idle and narrow is None:
                log.info("the source shows no modulation over its noise (%.2f times the noise's power, frame to "
                         "frame; 1 for a steady source): frames are not decoded until it does", pre.activity or 0.0)
            elif not self._idle:
                log.info("the source is modulated again (%.2f times the noise's power): decoding",
                         self.preprocessor.activity.last or pre.activity or 0.0)
        if pre.roi is not None and pre.binned != self._binned:
            self._binned = pre.binned
            bn = self.preprocessor.binning
            own = "unknown" if bn.own_snr_db is None else f"{bn.own_snr_db:.1f} dB"
            if pre.binned > 1:
                log.info("%s (SNR %s in its own 16 columns): each ROI column now averages %d of the source's "
                         "columns (the SNR auto reads from now on is the binned ROI's)",
                         "a scene only mlse holds at" if bn.for_cost else "noisy source", own, pre.binned)
            else:
                log.info("the ROI's 16 columns are the source's own again (SNR %s in them)", own)
        if pre.roi is not None and pre.plane and pre.plane != self._plane:
            self._plane_before, self._plane = self._plane, pre.plane
            self._log_plane(pre.plane)
        result.idle = pre.roi is not None and not pre.sending
        if pre.roi is None or result.idle:
            result.timings_ms = {"preprocess": 1e3 * (t1 - t0)}
            return result
        proposal = None
        declared = link
        # the binning follows the calibration's links (only auto's binning asks for them: _decoding_links)
        before = self._decoding_links(declared) if self.calibrate_every and self._auto is not None else None
        if self.calibrate_every:
            measured, result.calibration = self._calibrated(pre.roi, link)
            link, proposal = self._gate.links(link, measured)
        name, snr = self._choose(pre, link)
        if proposal is not None and self._auto is not None:
            # the calibration's link has not yet shown that it pays: both links decode this frame, with the same
            # equalizer, the costlier of the two links' choices: packet scores of two equalizers do not compare
            # (mlse's are surer than a CAE's on the same packets: a declared exposure 20 % long put auto on mlse,
            # the true one on cae+mlse, and the trial kept the declared), and the cheaper choice may decode
            # neither (20 % short: the threshold), where the trial would wait for its end
            name = self._auto.stronger(name, self._choose(pre, proposal, quiet=True)[0])
        out = self._equalize_and_decode(pre, link, frame, name, snr)
        result.snr_db = out.snr
        decode_s = out.decode_s
        if proposal is not None:
            alt = self._equalize_and_decode(pre, proposal, frame, name)
            decode_s += alt.decode_s
            mine, theirs = out.result.score(), alt.result.score()
            verdict = self._gate.record(mine, theirs)
            if verdict:
                log.info("%s", verdict)
            # this frame's packets: those of the link whose packets scored more (on a tie, the link in use now)
            if theirs > mine or (theirs == mine and self._gate.in_use is proposal):
                out = alt
            pre.roi.link = out.link
        if before is not None:
            self._follow_links(before, declared)
        t3 = time.perf_counter()
        result.exposure_us = out.link.exposure_us
        result.model = out.path.name if out.path else None
        result.equalizer = out.name
        result.warnings += out.warnings
        result.packets = out.result.packets
        result.candidates = out.result.candidates
        result.rejected = out.result.rejected
        result.timings_ms = {  # a frame that compares two timings counts both runs
            "preprocess": 1e3 * (t1 - t0),
            "equalize": 1e3 * (t3 - t1 - decode_s),
            "decode": 1e3 * decode_s,
        }
        return result


@dataclass
class _Decoded:
    link: LinkParams
    name: str
    path: Path | None
    snr: float | None
    warnings: list[str]
    result: DecodeResult
    decode_s: float  # the decoding stage's share of the time


class CalibrationGate:
    """Self-calibration where it pays: a calibrated link replaces the link in use only after it has
    decoded more, and surer, packets than that link from the same frames, or, where the packets cannot
    tell them apart, when it is far from it.

    The timing fit is a model of the rows; near a Manchester null, or on a source a few hundred rows
    tall, that model has little swing to fit, and it can come out several per cent off while it looks
    sure of itself (docs/other_camera.md: 584 us for a true and declared 789 us, with a chip period
    2.9 % long).  A decoded packet is evidence that does not share the fit's model: it passes the
    header, stuffing and trailer checks or it does not, and its score (the mean |soft bit|) says how
    clearly.  So while a calibrated link (the proposal) is on trial, each frame is decoded with both
    links and each link's packet scores are summed.  The trial ends when one sum leads by ``LEAD``;
    after ``MIN_FRAMES`` frames with packets seen, when one leads by ``MARGIN``.  Where they stay
    within ``MARGIN`` for ``TIE_FRAMES`` frames, or no packet shows in ``MAX_FRAMES`` frames, the
    packets do not care which: the proposal is adopted if its exposure is more than ``FAR`` from the
    link in use (a declared figure that is plainly wrong, e.g. a UVC camera's 100 us steps) and not
    used if it is within it (a fit a few per cent off near a null is likelier than a declared figure a
    few per cent off).  A proposal within ``CLOSE`` of the link that last won a trial needs no new one;
    a rejected proposal is not tried again until the calibration moves ``CLOSE`` away from it; a
    declared exposure that moves by more than ``CLOSE`` starts over.  The cost: a trial's frames are
    equalized and decoded twice (the first frames, and those after a measurement that moves the link).
    """

    MIN_FRAMES = 3
    TIE_FRAMES = 8
    MAX_FRAMES = 30
    LEAD = 1.5  # packets' worth of score
    MARGIN = 0.5
    FAR = 0.05  # relative exposure
    CLOSE = 0.01  # relative exposure
    CLOSE_SYMBOL = 1e-3  # relative symbol time: 0.16 chip over a 1,000-row frame at 6 rows a chip

    def __init__(self) -> None:
        self._reset(None)

    def _reset(self, declared: LinkParams | None) -> None:
        self.declared: LinkParams | None = declared
        self.in_use: LinkParams | None = declared
        self.verified: LinkParams | None = declared  # the link that last won a trial (or the declared one)
        self.proposal: LinkParams | None = None
        self.rejected: LinkParams | None = None
        self.frames = 0
        self.score_in_use = self.score_proposal = 0.0

    @classmethod
    def far(cls, a: LinkParams, b: LinkParams) -> bool:
        """Whether ``a``'s exposure is more than ``FAR`` from ``b``'s: a proposal the trial adopts on a tie."""
        return abs(a.exposure_us / b.exposure_us - 1.0) > cls.FAR

    @classmethod
    def close(cls, a: LinkParams, b: LinkParams | None) -> bool:
        return (b is not None and a.row_period_us == b.row_period_us
                and abs(a.exposure_us / b.exposure_us - 1.0) <= cls.CLOSE
                and abs(a.symbol_us / b.symbol_us - 1.0) <= cls.CLOSE_SYMBOL)

    def links(self, declared: LinkParams, measured: LinkParams) -> tuple[LinkParams, LinkParams | None]:
        """(the link to decode this frame with, a proposal to decode it with as well, or None)."""
        if declared != self.declared:
            if self.declared is not None and self.close(declared, self.declared) and self.in_use != self.declared:
                self.declared = declared  # the metadata's exposure jitters: a calibrated link in use stays
            else:
                self._reset(declared)
        in_use = self.in_use
        assert in_use is not None  # set by _reset from the declared link
        if measured == in_use:
            return in_use, None
        if self.close(measured, self.verified):  # a refinement of a link that has paid: taken as it is
            self.in_use, self.proposal = measured, None
            return measured, None
        if self.close(measured, self.rejected):
            return in_use, None
        if not self.close(measured, self.proposal):  # a new trial
            self.frames = 0
            self.score_in_use = self.score_proposal = 0.0
        self.proposal = measured
        return in_use, measured

    def record(self, in_use: float, proposal: float) -> str | None:
        """The summed packet scores of the link in use and of the proposal on one frame; returns a
        verdict to log, once one is reached."""
        assert self.proposal is not None and self.in_use is not None
        self.frames += 1
        self.score_in_use += in_use
        self.score_proposal += proposal
        a, b, n = self.score_in_use, self.score_proposal, self.frames
        seen = a + b > 0
        far = self.far(self.proposal, self.in_use)
        if b - a >= self.LEAD or (seen and n >= self.MIN_FRAMES and b - a > self.MARGIN):
            why = f"its packet scores {b:.1f} against {a:.1f} in {n} frames"
        elif a - b >= self.LEAD or (seen and n >= self.MIN_FRAMES and a - b > self.MARGIN):
            return self._reject(f"its packet scores {b:.1f} against {a:.1f} with", n)
        elif (seen and n >= self.TIE_FRAMES) or n >= self.MAX_FRAMES:
            evidence = f"packet scores {b:.1f} against {a:.1f}" if seen else "no packet either way"
            if not far:
                return self._reject(f"{evidence}, and it is within {self.FAR:.0%} of", n)
            why = f"{evidence} in {n} frames, and it is more than {self.FAR:.0%} away"
        else:
            return None
        old, self.in_use = self.in_use, self.proposal
        self.verified, self.proposal = self.in_use, None
        return (f"calibration: decoding with exposure {self.in_use.exposure_us:g} us, chip "
                f"{self.in_use.symbol_us:g} us (was {old.exposure_us:g} us, {old.symbol_us:g} us): {why}")

    def _reject(self, why: str, n: int) -> str:
        assert self.proposal is not None and self.in_use is not None
        self.rejected, self.proposal = self.proposal, None
        return (f"calibration: measured exposure {self.rejected.exposure_us:g} us, chip {self.rejected.symbol_us:g} us "
                f"not used: {why} {self.in_use.exposure_us:g} us, {self.in_use.symbol_us:g} us in {n} frames")


FALLBACK_CLIPPED = "mlse"  # the equalizer of a source that clips (_AutoState)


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
    # a source clipping in more than CLIP_ENTER of the ROI's rows (in the colour plane it is read from, the one
    # that clips least) is decoded by mlse, until under CLIP_LEAVE
    CLIP_ENTER = 0.05
    CLIP_LEAVE = 0.02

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
        self._key: tuple[LinkParams, float | None, bool] | None = None
        self._warned: set = set()
        self.clipping = False

    def _measure(self, roi) -> float | None:
        from receiver.frontend.snr import estimate_snr_db

        self._since_snr += 1
        if self.snr is not None and self._since_snr < self.SNR_EVERY:
            return self.snr
        s = estimate_snr_db(roi)
        bn = self.owner.preprocessor.binning
        if s is not None and bn.factor > 1 and bn.for_cost:
            # binned for mlse's sake, not for the noise: chosen as on the source's own columns, so mlse stays
            # (a cheaper path the binned SNR would let through lost packets on the other camera model, whose
            # frames the table was not measured on: docs/other_camera.md, finding 13)
            s = bn.own_snr(s)
        if s is not None:
            keep = self.SNR_MEMORY ** self._since_snr
            self.snr = s if self.snr is None else keep * self.snr + (1.0 - keep) * s
            self._since_snr = 0
        return self.snr

    def stronger(self, a: str, b: str) -> str:
        """Of two equalizers, the one the table ranks costlier (``a`` where they are the same or either is not
        in the table)."""
        order = self.table.methods if self.table is not None else []
        if a == b or a not in order or b not in order:
            return a
        return a if order.index(a) > order.index(b) else b

    def peek(self, link: LinkParams) -> tuple[str, float | None]:
        """What :meth:`equalizer` would choose for ``link`` at the SNR last measured, without measuring,
        logging or changing the choice in use (a frame decoded a second time, with a trial timing)."""
        name = self.owner.equalizer_name
        if self.table is None or name != "auto":
            return name, self.snr
        return self.table.choose(link, self.snr, current=self.current).name, self.snr

    def _clips(self, roi) -> float:
        """The share of the ROI's rows at the sensor's full scale (RoiSignal.clipped), with hysteresis: a scene
        counts as clipping from CLIP_ENTER on until it is under CLIP_LEAVE."""
        share = 0.0 if roi.clipped is None else float(np.count_nonzero(roi.clipped)) / max(roi.rows, 1)
        self.clipping = share > (self.CLIP_LEAVE if self.clipping else self.CLIP_ENTER)
        return share

    def equalizer(self, roi, link: LinkParams) -> tuple[str, float | None]:
        name = self.owner.equalizer_name
        if self.table is None or (name != "auto" and name not in self.table.points):
            return name, None
        share = self._clips(roi)
        # the table was measured on sources within full scale; of the equalizers only mlse models a clipped row
        # (receiver/equalizers/mlse.py, censored_metrics).  The threshold too fails there: its level comes from
        # the ROI's spread, which the clipped rows squeeze (the other camera model's monochrome sensor at 3 times
        # full scale, ESR 1.4: 3 of 90 packets, mlse 90)
        clipping = self.clipping and name != FALLBACK_CLIPPED
        if clipping and name != "auto" and ("clipping", name) not in self._warned:
            self._warned.add(("clipping", name))
            log.warning("equalizer %s on a source that clips in %.0f %% of its rows: outside its validated range "
                        "(every table cell is of a source within full scale; mlse models the clipping)",
                        name, 100 * share)
        snr = self._measure(roi)
        key = (link, None if snr is None else round(snr * 2) / 2, clipping)
        if key == self._key and self.current is not None:
            return self.current, snr
        self._key = key
        if name == "auto":
            choice = self.table.choose(link, snr, current=self.current)
            pick, reason, loud = choice.name, choice.reason, not choice.validated
            if clipping:
                pick, loud = FALLBACK_CLIPPED, True
                reason = (f"the source clips in {100 * share:.0f} % of its rows, in every colour plane (too bright for "
                          f"this exposure and gain): {pick}, the one equalizer that models a clipped row (within full "
                          f"scale: {choice.name})")
            if pick != self.current:
                (log.warning if loud else log.info)("auto: %s%s", f"{self.current} -> " if self.current else "", reason)
                self.current = pick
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
