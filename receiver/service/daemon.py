"""The occ-rx daemon: wires a frame source, the decoder and the sinks together.

Threads: a capture thread reads the camera into a bounded frame queue; the main thread
decodes frames and publishes packets (a serial sink writes from its own thread, so no
stage ever waits for the serial port).  For a live source a full frame queue drops the
oldest waiting frame and counts it; replay at full speed waits for the decoder instead.

Signals: SIGTERM/SIGINT finish the frame in hand, flush the serial queue for at most
``flush-timeout`` seconds and return 0; SIGHUP re-reads the config file and restarts the
source and decoder with the new settings (a bad new config is reported and ignored).
systemd: READY=1 once the camera streams, WATCHDOG=1 from the frame loop, STATUS= with the
live counters.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np

from receiver import __version__
from receiver.io.cameras.base import BadFrame, Camera, CameraError, CameraUnavailable, EndOfStream
from receiver.service.config import ConfigError, Settings, framing_from, link_from, load_settings, scene_overrides
from receiver.phy.link import LinkParams
from receiver.service.sdnotify import Notifier
from receiver.io.sinks import SerialSink, StdoutSink
from receiver.service.stats import Stats, format_stages, format_status
from receiver.types import Frame, SceneInfo

log = logging.getLogger("occ-rx")

EXIT_OK, EXIT_FAILURE, EXIT_CONFIG = 0, 1, 2

DecoderFactory = Callable[[SceneInfo, Settings], Any]  # -> object with .decode(frame) -> FrameResult
CameraFactory = Callable[[Settings], Camera]


class _End:
    """Queue marker: the source has ended (``error`` set when it ended by a fatal error)."""

    def __init__(self, error: str | None = None) -> None:
        self.error = error


# ---------------------------------------------------------------- factories
def live_scene(s: Settings) -> SceneInfo:
    base = SceneInfo(width=s.width, height=s.height, fps=s.fps)
    scene = replace(base, link=link_from(s, LinkParams()), framing=framing_from(s, base.framing),
                    **scene_overrides(s))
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


def default_decoder_factory(scene: SceneInfo, s: Settings):
    from receiver.pipeline import FrameDecoder

    from receiver.decoder import DecodeConfig

    defaults = DecodeConfig()
    decode = DecodeConfig(
        sync_threshold=getattr(s, "sync_threshold", None) or defaults.sync_threshold,
        min_bit_margin=s.min_bit_margin if getattr(s, "min_bit_margin", None) is not None else defaults.min_bit_margin,
        max_violations=s.max_violations if getattr(s, "max_violations", None) is not None else defaults.max_violations,
    )
    return FrameDecoder(scene, equalizer=s.equalizer, model=s.model, threads=s.threads, decode_config=decode,
                        calibrate_every=getattr(s, "calibrate_every", 0) or 0)


# ---------------------------------------------------------------- recording
def brightest_band(image: np.ndarray, scene: SceneInfo, band: int = 16) -> int:
    """First column of the ``band``-column window with the most light (the source's columns)."""
    img = np.asarray(image)
    if img.ndim == 3:
        plane = {"red": 0, "green": 1, "blue": 2}.get(scene.channel, 1)
        img = img[..., plane]
    prof = np.nan_to_num(img.astype(np.float64), nan=0.0, posinf=0.0, neginf=0.0).mean(axis=0)
    band = max(1, min(band, prof.size))
    sums = np.convolve(prof, np.ones(band), mode="valid")
    return int(np.argmax(sums))


def recording_directory(template: str, replay: str | None = None) -> Path:
    """Where ``--record TEMPLATE`` writes: ``strftime`` codes expanded (``rec-%Y%m%d-%H%M%S``);
    an existing recording is never overwritten (``-1``, ``-2``, ... is appended instead)."""
    path = Path(time.strftime(template))
    if replay is not None and path.resolve() == Path(replay).resolve():
        raise ConfigError(f"--record {template}: cannot record into the capture being replayed")
    base, n = path, 0
    while (path / "capture.json").exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    if n:
        log.info("%s holds a recording already; recording into %s", base, path)
    return path


class Recorder:
    """``--record DIR``: what the camera saw as a capture directory, the source's columns only.

    The columns are chosen on the first recorded frame (``columns`` wide, centred on the
    decoder's 16 ROI columns, or on the brightest 16-column band when it reports none) and kept for the whole recording; ``crop_x`` in capture.json says
    where they sit.  ``columns=0`` keeps whole frames.
    """

    def __init__(self, directory, columns: int = 64, fmt: str = "png") -> None:
        self.directory = Path(directory)
        self.columns = int(columns)
        self.fmt = fmt
        self.writer = None
        self.x0 = 0
        self.x1 = None
        self.written = 0

    def _open(self, frame: Frame, scene: SceneInfo, col0: int | None) -> None:
        from receiver.io.capture import CaptureWriter

        w = frame.image.shape[1]
        h = frame.image.shape[0]
        if self.columns and self.columns < w:
            first = col0 if col0 is not None else brightest_band(frame.image, scene)
            centre = int(first) + 8  # the decoder's ROI (16 columns) when it reports one
            self.x0 = int(min(max(0, centre - self.columns // 2), w - self.columns))
            self.x1 = self.x0 + self.columns
        else:
            self.x0, self.x1 = 0, w
        rec_scene = replace(scene, width=self.x1 - self.x0, height=h, crop_x=scene.crop_x + self.x0)
        if frame.exposure_us:
            rec_scene = replace(rec_scene, link=rec_scene.link.with_exposure(frame.exposure_us))
        self.writer = CaptureWriter(self.directory, rec_scene, fmt=self.fmt,
                                    extra={"recorded_by": f"occ-rx {__version__}", "source": frame.source})
        log.info("recording columns %d..%d of %d into %s", self.x0, self.x1 - 1, w, self.directory)

    def write(self, frame: Frame, scene: SceneInfo, col0: int | None = None) -> None:
        if self.writer is None:
            self._open(frame, scene, col0)
        img = frame.image[:, self.x0:self.x1]
        self.writer.write(replace(frame, image=np.ascontiguousarray(img)))
        self.written += 1

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


# ---------------------------------------------------------------- the daemon
@dataclass
class RunResult:
    exit_code: int
    stats: Stats


class Daemon:
    """Run the receiver until the source ends or a stop is requested.

    Args:
        settings: resolved settings (see :mod:`receiver.service.config`).
        cli_values: the command-line values, re-applied over the config file on SIGHUP.
        config_path: the config file to re-read on SIGHUP.
        camera_factory, decoder_factory: injected stages (defaults: the real ones).
        sinks: sinks to publish to (default: built from the settings).
        notifier: systemd notifier (default: from the environment).
        stdout: stream for the stdout sink (default ``sys.stdout``).
    """

    def __init__(self, settings: Settings, *, cli_values: dict | None = None,
                 config_path: str | Path | None = None,
                 camera_factory: CameraFactory = default_camera_factory,
                 decoder_factory: DecoderFactory = default_decoder_factory,
                 sinks: list | None = None, notifier: Notifier | None = None, stdout=None,
                 restart_backoff: tuple[float, float] = (0.5, 30.0)) -> None:
        self.settings = settings
        self.calibration: dict | None = None  # the decoder's latest self-calibration estimate
        self.cli_values = dict(cli_values or {})
        self.config_path = config_path
        self.camera_factory = camera_factory
        self.decoder_factory = decoder_factory
        self.notifier = notifier or Notifier()
        self.stats = Stats()
        self.stdout = stdout
        self.restart_backoff = restart_backoff
        self._sinks_given = sinks is not None
        self.sinks: list = list(sinks) if sinks is not None else self._make_sinks(settings)
        self._stop = threading.Event()
        self._reload = threading.Event()
        self._ready_sent = False
        self._warning_counts: dict[str, int] = {}
        self.frame_ms: list[float] = []

    # -- control (signal handlers call these) --------------------------------
    def request_stop(self, *_: Any) -> None:
        self._stop.set()

    def request_reload(self, *_: Any) -> None:
        self._reload.set()

    def install_signal_handlers(self) -> dict:
        """SIGTERM/SIGINT stop, SIGHUP reloads; returns the previous handlers (to restore)."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        wanted = {signal.SIGTERM: self.request_stop, signal.SIGINT: self.request_stop,
                  signal.SIGHUP: self.request_reload}
        return {sig: signal.signal(sig, handler) for sig, handler in wanted.items()}

    @staticmethod
    def restore_signal_handlers(previous: dict) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    # -- sinks ---------------------------------------------------------------
    def _sink_key(self, s: Settings) -> tuple:
        return (s.serial, s.baud, s.serial_format, s.serial_queue, s.serial_write_timeout, s.stdout)

    def _make_sinks(self, s: Settings) -> list:
        sinks: list = []
        if s.stdout:
            sinks.append(StdoutSink(self.stdout))
        if s.serial:
            sinks.append(SerialSink(s.serial, baudrate=s.baud, fmt=s.serial_format, capacity=s.serial_queue,
                                    write_timeout=s.serial_write_timeout))
            log.info("publishing %s on %s at %d baud", s.serial_format, s.serial, s.baud)
        return sinks

    def _close_sinks(self, timeout: float) -> None:
        for sink in self.sinks:
            sink.close(timeout)

    def sink_info(self) -> str:
        return ", ".join(s.info() for s in self.sinks if s.name != "stdout")

    # -- the capture thread --------------------------------------------------
    def _capture_loop(self, camera: Camera, frames: queue.Queue, session_stop: threading.Event) -> None:
        try:
            self._capture_frames(camera, frames, session_stop)
        except Exception as e:  # a bug or an unexpected backend error must end the run, not hang it
            log.exception("capture thread failed")
            self._put(frames, _End(f"capture failed: {type(e).__name__}: {e}"), camera, session_stop, force=True)

    def _capture_frames(self, camera: Camera, frames: queue.Queue, session_stop: threading.Event) -> None:
        backoff = self.restart_backoff[0]
        started = True  # the camera was started by the session before this thread
        while not session_stop.is_set():
            try:
                if not started:
                    camera.start()
                    started = True
                    log.info("camera %s restarted", camera.name)
                frame = camera.read()
            except EndOfStream:
                self._put(frames, _End(), camera, session_stop, force=True)
                return
            except BadFrame as e:
                self.stats.add("frames_bad")
                log.warning("bad frame skipped: %s", e)
                continue
            except CameraUnavailable as e:
                self._put(frames, _End(str(e)), camera, session_stop, force=True)
                return
            except CameraError as e:
                self.stats.add("camera_restarts")
                log.warning("camera %s failed (%s); restarting in %.1f s", camera.name, e, backoff)
                try:
                    camera.stop()
                except Exception as stop_err:
                    log.debug("camera stop failed: %s", stop_err)
                started = False
                session_stop.wait(backoff)
                backoff = min(backoff * 2, self.restart_backoff[1])
                continue
            backoff = self.restart_backoff[0]
            self.stats.add("frames_in")
            self._put(frames, frame, camera, session_stop)

    def _put(self, frames: queue.Queue, item, camera: Camera, session_stop: threading.Event,
             force: bool = False) -> None:
        if camera.live and not force:
            while True:
                try:
                    frames.put_nowait(item)
                    return
                except queue.Full:
                    try:
                        frames.get_nowait()  # the oldest waiting frame makes room
                        self.stats.add("frames_dropped")
                    except queue.Empty:
                        pass
        while not session_stop.is_set() or force:
            try:
                frames.put(item, timeout=0.2)
                return
            except queue.Full:
                if force and session_stop.is_set():
                    return

    # -- decoding ------------------------------------------------------------
    def _warn_result(self, frame: Frame, warnings) -> None:
        for w in warnings or ():
            n = self._warning_counts.get(w, 0) + 1
            self._warning_counts[w] = n
            if n == 1 or n % 100 == 0:
                log.warning("frame %d: %s%s", frame.index, w, f" (seen {n} times)" if n > 1 else "")

    def _handle(self, decoder, frame: Frame, recorder: Recorder | None, scene: SceneInfo) -> None:
        t0 = time.perf_counter()
        try:
            result = decoder.decode(frame)
        except Exception as e:  # a frame the decoder cannot handle is reported and skipped
            self.stats.add("decoder_errors")
            self.stats.add("frames_bad")
            log.error("frame %d (%s): decoding failed: %s: %s; skipped", frame.index, frame.source,
                      type(e).__name__, e)
            return
        t1 = time.perf_counter()
        for packet in result.packets:
            for sink in self.sinks:
                sink.publish(packet)
        t2 = time.perf_counter()
        self.stats.add("frames_decoded")
        self.stats.add("packets", len(result.packets))
        self.stats.add("candidates", int(getattr(result, "candidates", 0) or 0))
        self.stats.add("rejected", int(getattr(result, "rejected", 0) or 0))
        self.stats.time("decode", (t1 - t0) * 1e3)
        self.stats.time("publish", (t2 - t1) * 1e3)
        for k, v in (getattr(result, "timings_ms", None) or {}).items():
            self.stats.time(f"decode.{k}", float(v))
        self.frame_ms.append((t1 - t0) * 1e3)
        self._warn_result(frame, getattr(result, "warnings", ()))
        calibration = getattr(result, "calibration", None)
        if calibration:
            if self.calibration is None:
                log.info("calibration: %s", calibration)
            self.calibration = calibration
        if recorder is not None:
            t3 = time.perf_counter()
            try:
                recorder.write(frame, scene, getattr(result, "col0", None))
                if calibration and recorder.writer is not None:
                    recorder.writer.extra["calibration"] = calibration  # saved with capture.json
                self.stats.add("frames_recorded")
            except Exception as e:
                log.error("recording frame %d failed: %s", frame.index, e)
            self.stats.time("record", (time.perf_counter() - t3) * 1e3)

    def _report(self) -> None:
        status = format_status(self.stats, self.sink_info(), self.stats.window())
        log.info("stats: %s; time per frame: %s", status, format_stages(self.stats))
        if self.calibration:
            log.info("calibration: %s", self.calibration)
        self.notifier.status(status)

    # -- one session (until the end of the source, a stop, or a reload) -------
    def _session(self) -> int | None:
        s = self.settings
        rec_dir = recording_directory(s.record, s.replay) if s.record else None
        camera = self.camera_factory(s)
        backoff = self.restart_backoff[0]
        while True:
            try:
                camera.start()
                break
            except CameraError as e:
                self.stats.add("camera_restarts")
                log.warning("camera %s does not start (%s); retrying in %.1f s", camera.name, e, backoff)
                if self._stop.wait(backoff) or self._reload.is_set():
                    return None if self._reload.is_set() else EXIT_OK
                backoff = min(backoff * 2, self.restart_backoff[1])
        scene = camera.scene
        try:
            decoder = self.decoder_factory(scene, s)
        except Exception as e:  # a bad --model, --equalizer or link: a settings problem
            camera.stop()
            raise ConfigError(f"cannot build the decoder: {type(e).__name__}: {e}") from e
        recorder = Recorder(rec_dir, s.record_columns, s.record_format) if rec_dir else None
        frames: queue.Queue = queue.Queue(maxsize=s.frame_queue)
        session_stop = threading.Event()
        t = threading.Thread(target=self._capture_loop, args=(camera, frames, session_stop),
                             name="capture", daemon=True)
        t.start()
        exit_code: int | None = EXIT_OK
        last_report = time.monotonic()
        try:
            while True:
                if self._stop.is_set():
                    break
                if self._reload.is_set():
                    exit_code = None
                    break
                try:
                    item = frames.get(timeout=0.5)
                except queue.Empty:
                    item = None
                if isinstance(item, _End):
                    if item.error:
                        log.error("%s", item.error)
                        exit_code = EXIT_CONFIG
                    break
                if item is not None:
                    if not self._ready_sent:
                        self._ready_sent = True
                        self.notifier.ready(f"streaming from {camera.name}")
                        log.info("receiving from %s: %dx%d, exposure %.1f us, row period %.3f us, "
                                 "chip %.1f us (ESR %.2f)", camera.name, scene.width, scene.height,
                                 scene.link.exposure_us, scene.link.row_period_us, scene.link.symbol_us,
                                 scene.link.esr)
                    self._handle(decoder, item, recorder, camera.scene)
                    self.notifier.watchdog()
                if s.stats_interval and time.monotonic() - last_report >= s.stats_interval:
                    last_report = time.monotonic()
                    self._report()
        finally:
            session_stop.set()
            left = 0
            while True:
                try:
                    if not isinstance(frames.get_nowait(), _End):
                        left += 1
                except queue.Empty:
                    break
            if left:
                self.stats.add("frames_unprocessed", left)
            t.join(5.0)
            camera.stop()
            if recorder is not None:
                recorder.close()
        return exit_code

    def _reload_settings(self) -> None:
        self._reload.clear()
        self.notifier.reloading()
        self._ready_sent = False  # READY=1 again once the source streams, whatever the outcome
        try:
            new, path = load_settings(self.cli_values, self.config_path)
        except ConfigError as e:
            log.error("reload: %s; keeping the previous settings", e)
            return
        log.info("reloaded settings from %s", path or "the command line (no config file)")
        logging.getLogger("occ-rx").setLevel(new.log_level.upper())
        if not self._sinks_given and self._sink_key(new) != self._sink_key(self.settings):
            self._close_sinks(new.flush_timeout)
            self.sinks = self._make_sinks(new)
        self.settings = new

    def run(self) -> int:
        """Run to the end; returns the process exit code."""
        code: int | None = EXIT_OK
        try:
            while True:
                code = self._session()
                if code is None and not self._stop.is_set():
                    self._reload_settings()
                    continue
                break
        except (ConfigError, CameraUnavailable) as e:
            log.error("%s", e)
            code = EXIT_CONFIG
        finally:
            self.notifier.stopping()
            self._close_sinks(self.settings.flush_timeout)
            self.notifier.close()
        return EXIT_OK if code is None else code

    # -- end of run ----------------------------------------------------------
    def summary(self) -> str:
        c = self.stats.snapshot()["counts"]
        ms = np.asarray(self.frame_ms) if self.frame_ms else np.zeros(1)
        lines = [
            f"frames: {c['frames_decoded']} decoded of {c['frames_in']} read"
            + (f", {c['frames_bad']} bad frames skipped" if c['frames_bad'] else ", no bad frames")
            + (f", {c['frames_dropped']} dropped (decoder too slow)" if c['frames_dropped'] else "")
            + (f", {c['frames_unprocessed']} not decoded at stop" if c['frames_unprocessed'] else ""),
            f"packets: {c['packets']} published; {c['candidates']} header candidates, "
            f"{c['rejected']} rejected",
            f"time per frame: {ms.mean():.1f} ms mean, {np.median(ms):.1f} ms median, "
            f"{np.percentile(ms, 95):.1f} ms 95th percentile ({format_stages(self.stats)})",
        ]
        info = self.sink_info()
        if info:
            lines.append(info)
        return "\n".join(lines)
