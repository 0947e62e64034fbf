"""The occ-rx daemon: wires a frame source, the decoder and the sinks together.

Threads: a capture thread (:mod:`receiver.service.capture_thread`) reads the camera into a
bounded frame queue; the main thread decodes frames and publishes packets to the sinks
(:mod:`receiver.service.outputs`; a serial sink writes from its own thread, so no stage ever
waits for the serial port).  For a live source a full frame queue drops the oldest waiting
frame and counts it; replay at full speed waits for the decoder instead.

Faults: a camera fault (any exception of the backend but :class:`CameraUnavailable`) restarts
the camera with back-off, forever; a camera missing at start is waited for the same way.  A
camera whose ``read()`` has not returned for ``stall-timeout`` seconds is stopped and opened
again; if its thread still does not come back the daemon exits with status 1 so that systemd
restarts the process.  Exit statuses (docs/daemon.md): 0 done or stopped, 1 failure (systemd
restarts), 2 bad settings or input (systemd does not).

Signals: SIGTERM/SIGINT finish the frame in hand, flush the serial queue for at most
``flush-timeout`` seconds and return 0; SIGHUP re-reads the config file and restarts the
source and decoder with the new settings (a bad new config is reported and ignored; a replay
goes on from the first frame not yet decoded).  Start-up: the decoder is built and warmed up (its
models loaded and run once) on the scene the camera expects before the camera starts, so that the
first frames are decoded in time.  systemd: READY=1 once the camera streams,
WATCHDOG=1 from the main loop, STATUS= with the live counters.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from dataclasses import fields
from pathlib import Path
from types import FrameType
from typing import Any, Callable, TextIO

from receiver.io.cameras.base import Camera, CameraUnavailable
from receiver.io.sinks import Sink
from receiver.messages.codec import MessageReceiver
from receiver.service.capture_thread import Busy, CaptureThread, End, QueueItem, start_with_backoff
from receiver.service.config import ConfigError, Settings, load_settings
from receiver.service.outputs import Outputs
from receiver.service.ratelimit import WarningLimiter
from receiver.service.recording import Recorder, recording_directory
from receiver.service.sdnotify import Notifier
from receiver.service.stages import (CameraFactory, Decoder, DecoderFactory, adjust_scene, default_camera_factory,
                                     default_decoder_factory, live_scene)
from receiver.service.stats import FrameTimes, Stats, format_stages, format_status
from receiver.types import Frame, SceneInfo, utc_time

log = logging.getLogger("occ-rx")

EXIT_OK, EXIT_FAILURE, EXIT_CONFIG = 0, 1, 2
_RESTART = -1  # a session's outcome: start a new session with the same settings (a hung camera)

__all__ = ["Daemon", "EXIT_OK", "EXIT_FAILURE", "EXIT_CONFIG", "adjust_scene", "default_camera_factory",
           "default_decoder_factory", "live_scene", "recording_directory"]

SignalHandler = Callable[[int, "FrameType | None"], Any] | int | None


def _scene_change(old: SceneInfo | None, new: SceneInfo) -> str:
    """What differs between two scenes, for the log (``exposure_us 444.0 -> 400.0``)."""
    if old is None:
        return "none expected"
    parts = []
    for k in fields(new):
        a, b = getattr(old, k.name), getattr(new, k.name)
        if k.name == "link" and a != b:
            parts += [f"{f.name} {getattr(a, f.name)} -> {getattr(b, f.name)}" for f in fields(b)
                      if getattr(a, f.name) != getattr(b, f.name)]
        elif a != b:
            parts.append(f"{k.name} {a} -> {b}")
    return ", ".join(parts)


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
        restart_backoff: first and longest delay between camera restarts, in seconds.
    """

    def __init__(self, settings: Settings, *, cli_values: dict[str, Any] | None = None,
                 config_path: str | Path | None = None,
                 camera_factory: CameraFactory = default_camera_factory,
                 decoder_factory: DecoderFactory = default_decoder_factory,
                 sinks: list[Sink] | None = None, notifier: Notifier | None = None, stdout: TextIO | None = None,
                 restart_backoff: tuple[float, float] = (0.5, 30.0)) -> None:
        self.settings = settings
        self.calibration: dict[str, Any] | None = None  # the decoder's latest self-calibration estimate
        self.cli_values = dict(cli_values or {})
        self.config_path = config_path
        self.camera_factory = camera_factory
        self.decoder_factory = decoder_factory
        self.notifier = notifier or Notifier()
        self.stats = Stats()
        self.restart_backoff = restart_backoff
        self.outputs = Outputs(settings, stdout=stdout, sinks=sinks)
        self.messages = self._message_receiver(settings)
        # the periods of the warning limiter are the statistics intervals (it rolls by itself when those are off)
        self.warnings = WarningLimiter(log, settings.stats_interval, auto_roll=not settings.stats_interval)
        self.frame_times = FrameTimes()
        self._stop = threading.Event()
        self._reload = threading.Event()
        self._wake = threading.Event()  # set by either: ends a wait for the camera
        self._camera_missing = threading.Event()
        self._ready_sent = False
        self._resume: tuple[str, int] | None = None  # (replay directory, next frame) after a reload

    # -- control (signal handlers call these) --------------------------------
    def request_stop(self, *_: object) -> None:
        self._stop.set()
        self._wake.set()

    def request_reload(self, *_: object) -> None:
        self._reload.set()
        self._wake.set()

    def install_signal_handlers(self) -> dict[int, SignalHandler]:
        """SIGTERM/SIGINT stop, SIGHUP reloads; returns the previous handlers (to restore)."""
        if threading.current_thread() is not threading.main_thread():
            return {}
        wanted = {signal.SIGTERM: self.request_stop, signal.SIGINT: self.request_stop,
                  signal.SIGHUP: self.request_reload}
        return {sig: signal.signal(sig, handler) for sig, handler in wanted.items()}

    @staticmethod
    def restore_signal_handlers(previous: dict[int, SignalHandler]) -> None:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

    @staticmethod
    def _message_receiver(s: Settings) -> MessageReceiver | None:
        """``--output messages``: the message layer between the decoder and the sinks."""
        if s.output != "messages":
            return None
        rx = MessageReceiver(s.profile)
        log.info("publishing messages: %s", rx.profile.describe())  # the receiver's side of the contract
        return rx

    @property
    def sinks(self) -> list[Sink]:
        return self.outputs.sinks

    def sink_info(self) -> str:
        return self.outputs.info()

    # -- one frame -------------------------------------------------------------
    def _handle(self, decoder: Decoder, frame: Frame, recorder: Recorder | None, scene: SceneInfo) -> None:
        t0 = time.perf_counter()
        try:
            result = decoder.decode(frame)
        except Exception as e:  # a frame the decoder cannot handle is reported and skipped
            self.stats.add("decoder_errors")
            self.warnings.warn(f"decoding failed: {type(e).__name__}: {e}; skipped",
                               where=f"frame {frame.index} ({frame.source})", level=logging.ERROR)
            return
        t1 = time.perf_counter()
        now = utc_time()  # one wall-clock time for the lines of a frame
        for packet in result.packets:
            if self.messages is None:
                self.outputs.publish(packet, now)
                continue
            for message in self.messages.push(packet):
                self.outputs.publish(message, now)
                self.stats.add("messages")
        t2 = time.perf_counter()
        self.stats.add("frames_decoded")
        if getattr(result, "idle", False):
            self.stats.add("frames_idle")
        self.stats.add("packets", len(result.packets))
        self.stats.add("candidates", result.candidates)
        self.stats.add("rejected", result.rejected)
        self.stats.time("decode", (t1 - t0) * 1e3)
        self.stats.time("publish", (t2 - t1) * 1e3)
        for k, v in result.timings_ms.items():
            self.stats.time(f"decode.{k}", float(v))
        self.frame_times.add((t1 - t0) * 1e3)
        for w in result.warnings:
            self.stats.add("warnings")
            self.warnings.warn(w, where=f"frame {frame.index}")
        if result.calibration:
            if self.calibration is None:
                log.info("calibration: %s", result.calibration)
            self.calibration = result.calibration
        if recorder is not None:
            t3 = time.perf_counter()
            recorder.write(frame, scene, result.col0, result.calibration)
            self.stats.time("record", (time.perf_counter() - t3) * 1e3)

    def _release(self, decoder: Decoder, held: list[Frame], recorder: Recorder | None, scene: SceneInfo) -> int:
        """Prime the decoder with the held first frames of a stream, then decode them in order; returns the
        index after the last."""
        try:
            n = decoder.prime(held)  # type: ignore[attr-defined]
            log.debug("primed the ambient-pattern average with %d of the first %d frames", n, len(held))
        except Exception as e:  # priming is an aid: without it the frames decode as they would have
            self.warnings.warn(f"priming the decoder failed: {type(e).__name__}: {e}",
                               where=f"frames {held[0].index}-{held[-1].index}", level=logging.WARNING)
        for frame in held:
            self._handle(decoder, frame, recorder, scene)
            if self._ready_sent:  # the held frames are the main loop's work: its watchdog goes on
                self.notifier.watchdog()
        return held[-1].index + 1

    def _report(self) -> None:
        rolled = self.warnings.roll_up()
        if rolled:
            log.warning("%s", rolled)
        status = format_status(self.stats, self.sink_info(), self.stats.window())
        log.info("stats: %s; time per frame: %s", status, format_stages(self.stats))
        if self.calibration:
            log.info("calibration: %s", self.calibration)
        self.notifier.status(status)
        if self.settings.get("stats_lines"):
            self.outputs.publish_stats(self.stats)

    # -- one session (until the end of the source, a stop, a reload or a hung camera) --
    def _notify_ready(self, status: str) -> None:
        if self._ready_sent:
            self.notifier.status(status)
        else:
            self._ready_sent = True
            self.notifier.ready(status)

    def _start_camera(self, camera: Camera) -> bool | None:
        """Start the camera, waiting for a missing one (watchdog pings go on); False if a stop or reload
        came first, None if it came while start() hung (the camera is then left alone)."""
        stop = threading.Event()
        done: dict[str, BaseException | bool] = {}
        busy = Busy()

        def starter() -> None:
            try:
                done["ok"] = start_with_backoff(camera, stop, self.stats, self.restart_backoff, self.warnings,
                                                self._camera_missing, busy=busy)
            except BaseException as e:  # noqa: BLE001 - CameraUnavailable, or whatever the backend raised
                done["error"] = e

        t = threading.Thread(target=starter, name="camera-start", daemon=True)
        t.start()
        woken: float | None = None
        while t.is_alive():
            t.join(0.5)
            if woken is not None and time.monotonic() - woken > 5.0:
                log.error("camera %s: start() does not return; leaving it", camera.name)
                return None  # a stop must work even while start() hangs (the thread is a daemon thread)
            if self._camera_missing.is_set():
                # the service is up and waits for its camera: READY=1 now, or systemd's start timeout
                # would kill it and count a failed start.  The watchdog is fed only while no start()
                # hangs: a hung start() is systemd's to end
                self._notify_ready(f"waiting for camera {camera.name}")
                if not busy.stalled(self.settings.stall_timeout):
                    self.notifier.watchdog()
            if self._wake.is_set() and woken is None:
                woken = time.monotonic()
                stop.set()
        error = done.get("error")
        if isinstance(error, BaseException):
            raise error
        return bool(done.get("ok")) and not self._wake.is_set()

    def _session(self) -> int | None:
        """One run of the source; returns an exit code, None for a reload, or _RESTART."""
        s = self.settings
        rec_dir = recording_directory(s.record, s.replay, s.record_force) if s.record else None
        camera = self.camera_factory(s)
        if self._resume is not None and s.replay and self._resume[0] == s.replay:
            camera.skip_to(self._resume[1])
        self._resume = None
        # the decoder first, models loaded and run once: a live camera streams from start(), and
        # frames it delivers while a model still loads are lost (7 of 3,000 paced: docs/pi.md)
        expected = camera.expected_scene()
        decoder = self._build_decoder(expected) if expected is not None else None
        started = self._start_camera(camera)
        if not started:
            if started is False:
                camera.stop()
            return None if self._reload.is_set() else EXIT_OK
        scene = camera.scene
        if decoder is None or scene != expected:
            if decoder is not None:
                log.info("camera %s: the frames' scene is not the expected one (%s); building the decoder again",
                         camera.name, _scene_change(expected, scene))
            try:
                decoder = self._build_decoder(scene)
            except ConfigError:
                camera.stop()
                raise
        recorder = Recorder(rec_dir, s.record_columns, s.record_format, self.stats, self.warnings) \
            if rec_dir else None
        frames: queue.Queue[QueueItem] = queue.Queue(maxsize=s.frame_queue)
        capture = CaptureThread(camera, frames, self.stats, self.warnings, self.restart_backoff,
                                self._camera_missing)
        capture.start()
        exit_code: int | None = EXIT_OK
        last_report = time.monotonic()
        next_index: int | None = None  # the frame after the last one handled (where a reload resumes)
        streaming = False
        # a stream's first frames are held and given to the decoder to prime (its ambient-pattern average),
        # then decoded in order: a start-up delay of that many frames, nothing reordered or lost
        held: list[Frame] = []
        hold = int(getattr(decoder, "prime_frames", 0)) if callable(getattr(decoder, "prime", None)) else 0
        holding = hold > 0
        try:
            while True:
                if self._stop.is_set():
                    break
                if self._reload.is_set():
                    exit_code = None
                    break
                try:
                    item: QueueItem | None = frames.get(timeout=0.5)
                except queue.Empty:
                    item = None
                if isinstance(item, End):
                    if held and holding:  # a stream shorter than the hold: its frames, then its counts
                        holding = False
                        next_index = self._release(decoder, held, recorder, camera.scene)
                        self.notifier.status(format_status(self.stats, self.sink_info(), self.stats.window()))
                    if item.error:
                        log.error("%s", item.error)
                        exit_code = EXIT_FAILURE if item.fatal else EXIT_CONFIG
                    break
                if item is not None:
                    if not streaming:
                        streaming = True
                        self._notify_ready(f"streaming from {camera.name}")
                        log.info("receiving from %s: %dx%d, exposure %.1f us, row period %.3f us, "
                                 "chip %.1f us (ESR %.2f)", camera.name, scene.width, scene.height,
                                 scene.link.exposure_us, scene.link.row_period_us, scene.link.symbol_us,
                                 scene.link.esr)
                    if holding:
                        held.append(item)
                        if len(held) >= hold:
                            holding = False
                            next_index = self._release(decoder, held, recorder, camera.scene)
                    else:
                        self._handle(decoder, item, recorder, camera.scene)
                        next_index = item.index + 1
                elif capture.busy.stalled(s.stall_timeout):
                    exit_code = self._unstick(capture)
                    break
                if self._ready_sent:
                    self.notifier.watchdog()
                if s.stats_interval and time.monotonic() - last_report >= s.stats_interval:
                    last_report = time.monotonic()
                    self._report()
        finally:
            if held and holding:  # the stream ended (or stops) while its first frames were held: decode them
                next_index = self._release(decoder, held, recorder, camera.scene)
            capture.stop.set()
            # join first, so that no frame is queued after the count below (a thread known stuck gets no 5 s more)
            joined = capture.join(0.5 if exit_code == EXIT_FAILURE else 5.0)
            left = 0
            while True:
                try:
                    if isinstance(frames.get_nowait(), Frame):
                        left += 1
                except queue.Empty:
                    break
            if left:
                self.stats.add("frames_unprocessed", left)
            if joined:
                camera.stop()
            if recorder is not None:
                recorder.close()
        if exit_code in (None, _RESTART) and s.replay and next_index is not None:
            self._resume = (s.replay, next_index)  # the next session goes on there: no packet twice
        return exit_code

    def _build_decoder(self, scene: SceneInfo) -> Decoder:
        """The decoder for ``scene``, warmed up (its equalizers built and run once) if it can be."""
        t0 = time.perf_counter()
        try:
            decoder = self.decoder_factory(scene, self.settings)
            warm_up = getattr(decoder, "warm_up", None)
            warmed = warm_up() if callable(warm_up) else None
        except ConfigError:
            raise
        except Exception as e:  # a bad --model, --equalizer or link: a settings problem
            raise ConfigError(f"cannot build the decoder: {type(e).__name__}: {e}") from e
        if warmed is not None:
            log.info("decoder ready in %.0f ms (equalizers built and run once: %s)",
                     (time.perf_counter() - t0) * 1e3, ", ".join(warmed) or "none")
        return decoder

    def _unstick(self, capture: CaptureThread) -> int:
        """The camera's read() hangs: stop the camera from here; restart, or exit 1 if its thread stays stuck."""
        camera = capture.camera
        self.stats.add("camera_restarts")
        log.error("camera %s: no frame for %.0f s (read() or start() hangs); stopping and reopening it",
                  camera.name, capture.busy.stalled(0.0))
        capture.stop.set()
        try:
            camera.stop()
        except Exception as e:
            log.debug("camera stop failed: %s", e)
        if capture.join(5.0):
            return _RESTART
        log.error("camera %s: read() or start() still hangs after stop(); exiting with status 1 for systemd "
                  "to restart the service", camera.name)
        return EXIT_FAILURE

    def _reload_settings(self) -> None:
        self._reload.clear()
        self._wake.clear()
        self.notifier.reloading()
        self._ready_sent = False  # READY=1 again once the source streams, whatever the outcome
        try:
            new, path = load_settings(self.cli_values, self.config_path)
        except ConfigError as e:
            log.error("reload: %s; keeping the previous settings", e)
            return
        log.info("reloaded settings from %s", path or "the command line (no config file)")
        logging.getLogger("occ-rx").setLevel(new.log_level.upper())
        self.outputs.reload(new, self.settings.flush_timeout)
        if (new.output, new.profile) != (self.settings.output, self.settings.profile):
            self.messages = self._message_receiver(new)
        self.warnings.interval = new.stats_interval or self.warnings.interval
        self.warnings.auto_roll = not new.stats_interval
        self.settings = new

    def run(self) -> int:
        """Run to the end; returns the process exit code (EXIT_OK, EXIT_FAILURE or EXIT_CONFIG)."""
        code: int | None = EXIT_OK
        try:
            while True:
                code = self._session()
                if code == _RESTART and not self._stop.is_set():
                    continue
                if code is None and not self._stop.is_set():
                    self._reload_settings()
                    continue
                break
        except (ConfigError, CameraUnavailable) as e:
            log.error("%s", e)
            code = EXIT_CONFIG
        finally:
            rolled = self.warnings.roll_up()
            if rolled:
                log.warning("%s", rolled)
            self.notifier.stopping()
            if self.settings.get("stats_lines"):
                self.outputs.publish_stats(self.stats)  # the run's final counts
            self.outputs.close(self.settings.flush_timeout)
            self.notifier.close()
        return EXIT_OK if code in (None, _RESTART) else int(code)

    # -- end of run ----------------------------------------------------------
    def summary(self) -> str:
        c = self.stats.snapshot()["counts"]
        lines = [
            f"frames: {c['frames_decoded']} decoded of {c['frames_in']} read"
            + (f" ({c['frames_idle']} with the source not sending)" if c['frames_idle'] else "")
            + (f", {c['frames_bad']} bad frames skipped" if c['frames_bad'] else ", no bad frames")
            + (f", {c['decoder_errors']} failed to decode" if c['decoder_errors'] else "")
            + (f", {c['frames_dropped']} dropped (decoder too slow)" if c['frames_dropped'] else "")
            + (f", {c['frames_unprocessed']} not decoded at stop" if c['frames_unprocessed'] else ""),
            f"packets: {c['packets']} {'decoded' if self.messages is not None else 'published'}; {c['candidates']} header candidates, "
            f"{c['rejected']} rejected",
            f"time per frame: {self.frame_times.describe()} ({format_stages(self.stats)})",
        ]
        if self.messages is not None:
            m = self.messages.stats
            lines.append(f"messages ({self.messages.profile.name}): {m.messages} published, "
                         f"{m.duplicate_messages} repeats suppressed, {m.blocks} blocks decoded, "
                         f"{m.bad_packets} packets failed their CRC, {m.bad_records} records failed CRC-32")
        if c["camera_restarts"]:
            lines.append(f"camera restarts: {c['camera_restarts']}")
        if c["frames_recorded"] or c["record_errors"]:
            lines.append(f"recorded: {c['frames_recorded']} frames"
                         + (f", {c['record_errors']} write errors" if c["record_errors"] else ""))
        info = self.sink_info()
        if info:
            lines.append(info)
        return "\n".join(lines)
