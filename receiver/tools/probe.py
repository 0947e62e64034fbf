"""``occ-rx probe``: measure a camera's row period and true exposure, print the config lines to use.

    occ-rx probe --capture DIR --square-hz 5291              a recorded square wave of known frequency
    occ-rx probe --camera picamera2 --square-hz 5291 --exposure-us 444
    occ-rx probe --capture DIR --packets --symbol-us 94.5    a known packet stream (the link's chip time)

Point the camera at the LED, driven with a square wave (or the transmitter's packets), capture a
few frames (or give a capture directory) and the probe:

1. finds the source's columns and lit rows as the receiver does (the preprocessing's search);
2. per frame, fits the rolling-shutter model (:mod:`receiver.phy.exposure`: each row the mean
   of the waveform over the exposure) to the band signal: the half period ``P`` of the square
   wave and the exposure ``E``, both in rows, by the decision-free least squares of
   :func:`receiver.equalizers.calibration.fit_timing` (the chips of a square wave are known:
   1, 0, 1, 0, ...); a packet stream goes through the MLSE-directed
   :func:`~receiver.equalizers.calibration.measure_timing` instead;
3. turns rows into time: a square wave of ``f`` Hz has ``P = 1 / (2 f Ts)``, so
   ``Ts = 1 / (2 f P)``; a packet stream's chip lasts ``symbol_us``, so ``Ts = symbol_us / P``;
   the exposure is ``E * Ts``;
4. prints ``row-period-us`` / ``exposure-us`` (and ``camera-model`` where the camera table
   (:mod:`receiver.phy.sensors`) has an entry that agrees) for ``/etc/occ-rx/occ-rx.toml``;
5. saves a preview PNG: the frame with the found columns and lit rows marked and the band
   signal plotted beside it (OpenCV drawing; no matplotlib on a Pi).

Bad input is a one-line error and exit status 2: no modulated source, no square wave at the
given frequency, an unknown camera model, an unreadable capture.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from receiver.phy import exposure as expo

EXIT_BAD = 2


class ProbeError(ValueError):
    """What the probe cannot measure, said in one line."""


@dataclass
class ProbeResult:
    row_period_us: float
    exposure_us: float
    half_period_rows: float  # P
    exposure_rows: float  # E
    frames: int
    spread_us: float  # the row period's spread over the frames (max - min)
    col0: int
    lit: tuple[int, int]
    camera_model: str | None = None
    plane: str = ""  # the colour plane the band signal came from (the preprocessing's choice)
    clipped: float = 0.0  # the largest share of the source's rows at full scale in one frame, in that plane

    def warnings(self) -> list[str]:
        """What the user should change before trusting the figures."""
        if self.clipped < 0.02:
            return []
        return [f"the source is at full scale in {100 * self.clipped:.0f} % of its rows ({self.plane} plane): "
                f"lower the exposure or the gain until it is not; the fit models unclipped rows, so the "
                f"exposure it measures is off"]

    def config_lines(self, symbol_us: float | None = None) -> list[str]:
        lines = [f"row-period-us = {self.row_period_us:.4f}", f"exposure-us = {self.exposure_us:.1f}"]
        if symbol_us:
            lines.append(f"symbol-us = {symbol_us:g}")
        if self.camera_model:  # a comment until the camera-model setting exists in every build
            lines.insert(0, f'# camera-model = "{self.camera_model}"   (the camera table agrees: --camera-model)')
        return lines


# ----------------------------------------------------------------------------- measuring
def band_signal(frames, scene) -> tuple[list[np.ndarray], list[np.ndarray], int, tuple[int, int], str, float]:
    """The per-row signal of the source's columns in each frame (the preprocessing's ROI, linear light), the
    source's columns and lit rows, the colour plane read and the largest share of lit rows at full scale."""
    from receiver.frontend.preprocess import PreprocessConfig, Preprocessor

    # the probe's square wave repeats within a few frames: no ambient pattern is taken out of it
    config = PreprocessConfig()
    pre = Preprocessor(scene, replace(config, ambient=replace(config.ambient, enabled=False)))
    ys, valids, results = [], [], []
    last = None
    for f in frames:
        r = pre.process(f)
        results.append(r)
        last = r if r.roi is not None else last
    modulated = [r for r in results if r.roi is not None and r.modulated]
    if last is None:
        raise ProbeError("no lit source found in the frames: is the LED in view, in focus and bright enough?")
    if not modulated:
        raise ProbeError("the source is lit but shows no bands: is the LED blinking (a square wave or the "
                         "transmitter's packets) and the exposure shorter than its period?")
    frame_lit = (0, 0)
    clipped = 0.0
    for r in modulated:
        roi = r.roi
        assert roi is not None and roi.valid is not None
        a, b = roi.lit if roi.lit is not None else (0, roi.rows)
        y = roi.pixels[a:b].mean(axis=1).astype(np.float64)
        ys.append(y)
        valids.append(roi.valid[a:b] & np.isfinite(y))
        frame_lit = (roi.row0 + a, roi.row0 + b)
        if roi.clipped is not None and b > a:
            clipped = max(clipped, float(np.count_nonzero(roi.clipped[a:b])) / (b - a))
    return ys, valids, int(modulated[-1].col0 or 0), frame_lit, modulated[-1].plane, clipped


def spectral_half_period(y: np.ndarray, min_rows: float = 1.5) -> tuple[float, float]:
    """(half period in rows, peak-to-median power ratio) of the strongest periodic component."""
    n = y.size
    x = y - np.convolve(y, np.ones(31) / 31, mode="same") if n > 62 else y - y.mean()
    spec = np.abs(np.fft.rfft(x * np.hanning(n))) ** 2
    k_max = int(n / (2 * min_rows))
    band = spec[2:k_max] if k_max > 3 else spec[2:]
    if band.size < 4:
        raise ProbeError(f"the lit rows ({n}) are too few to measure a period")
    k = int(np.argmax(band)) + 2
    # parabolic interpolation of the peak
    if 1 <= k < spec.size - 1:
        a, b, c = np.log(spec[k - 1 : k + 2] + 1e-30)
        k = k + 0.5 * (a - c) / (a - 2 * b + c) if (a - 2 * b + c) != 0 else k
    ratio = float(band.max() / (np.median(band) + 1e-30))
    return n / (2.0 * k), ratio


def fit_square_wave(y: np.ndarray, valid: np.ndarray, half_period: float):
    """Fit E (rows), P (rows), phase, gain, offset of a square wave seen through the exposure window."""
    from receiver.equalizers.calibration import fit_timing

    n = y.size
    n_chips = int(math.ceil(n / half_period)) + 8
    chips = (np.arange(n_chips) % 2 == 0).astype(np.float64)  # 1, 0, 1, 0, ...
    lo, hi = np.percentile(y[valid], [2, 98])
    best = None
    t = np.arange(n, dtype=np.float64)
    for e_frac in (0.1, 0.3, 0.6, 0.9, 1.3, 1.7):  # starting exposures, in half periods
        e = e_frac * half_period
        for ph in np.linspace(0, 2 * half_period, 8, endpoint=False):
            c0 = -4 * half_period - ph
            m = expo.integrate_rows(chips, c0, half_period, t, e)
            span = float(m.max() - m.min())
            if span <= 1e-9:
                continue
            g = (hi - lo) / span
            o = lo - g * float(m.min())
            sse = float(np.sum(((g * m + o) - y)[valid] ** 2))
            if best is None or sse < best[0]:
                best = (sse, e, c0, g, o)
    if best is None:
        return None
    _, e, c0, g, o = best
    return fit_timing(y, valid, chips, e, half_period, c0, g, o, iterations=8, fit_period=True)


def probe(frames, scene, square_hz: float | None = None, symbol_us: float | None = None,
          camera_model: str | None = None, min_ratio: float = 20.0) -> tuple[ProbeResult, np.ndarray]:
    """Measure the row period and exposure from ``frames``; returns the result and the last frame's signal."""
    from receiver.phy.sensors import lookup

    mode = lookup(camera_model) if camera_model else None
    if (square_hz is None) == (symbol_us is None):
        raise ProbeError("give the square wave's frequency (--square-hz) or the packet stream's chip time "
                         "(--packets --symbol-us)")
    ys, valids, col0, lit, plane, clipped = band_signal(frames, scene)
    ts_list, e_list, p_list, e_rows = [], [], [], []
    for y, v in zip(ys, valids):
        if square_hz is not None:
            half, ratio = spectral_half_period(np.where(v, y, np.median(y)))
            if ratio < min_ratio:
                continue
            fit = fit_square_wave(y, v, half)
            if fit is None:
                continue
            p = fit.chip_period_rows
            ts = 1e6 / (2.0 * square_hz * p)
        else:
            from receiver.equalizers.calibration import measure_timing

            assert symbol_us is not None
            ts0 = mode.row_period_us if mode else scene.link.row_period_us
            fit = measure_timing(y, v, scene.link.exposure_us / ts0, symbol_us / ts0, search=0.25)
            if fit is None:
                continue
            p = fit.chip_period_rows
            ts = symbol_us / p
        ts_list.append(ts)
        p_list.append(p)
        e_rows.append(fit.exposure_rows)
        e_list.append(fit.exposure_rows * ts)
    if not ts_list:
        what = (f"a square wave of {square_hz:g} Hz" if square_hz is not None
                else f"a packet stream with {symbol_us:g} us chips")
        raise ProbeError(f"no {what} found in the source's band signal (no clear periodic bands; check the "
                         f"frequency, that the LED is driven, and that the exposure is shorter than a period)")
    ts = statistics.median(ts_list)
    ex = statistics.median(e_list)
    res = ProbeResult(ts, ex, statistics.median(p_list), statistics.median(e_rows), len(ts_list),
                      max(ts_list) - min(ts_list), int(col0), lit, plane=plane, clipped=clipped)
    if mode is not None and abs(mode.row_period_us - ts) <= 0.02 * mode.row_period_us:
        res.camera_model = mode.name
    return res, ys[-1]


# ----------------------------------------------------------------------------- the preview
def preview_image(frame_plane: np.ndarray, col0: int, columns: int, lit: tuple[int, int], signal: np.ndarray,
                  text: list[str], panel: int = 320) -> np.ndarray:
    """The frame (8-bit gray, stretched) with the found columns (green) and lit rows (red) marked, and the
    band signal plotted beside it (level across, row down), with the result written on it."""
    img = np.asarray(frame_plane, dtype=np.float64)
    lo, hi = np.percentile(img, [1, 99.9])
    gray = np.clip((img - lo) / max(hi - lo, 1e-9) * 255, 0, 255).astype(np.uint8)
    h, w = gray.shape
    canvas = np.full((h, w + panel, 3), 32, np.uint8)
    canvas[:, :w] = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    thick = max(1, h // 540)
    x0, x1 = int(col0), int(col0) + columns - 1
    cv2.rectangle(canvas, (x0 - 2, 0), (x1 + 2, h - 1), (0, 220, 0), thick)  # the ROI columns
    for r in lit:
        cv2.line(canvas, (0, int(r)), (w + panel - 1, int(r)), (0, 0, 230), thick)  # the lit rows
    s = np.asarray(signal, dtype=np.float64)
    if s.size > 1:
        s = (s - s.min()) / max(float(s.max() - s.min()), 1e-12)
        xs = (w + 10 + s * (panel - 20)).astype(np.int32)
        ys = (int(lit[0]) + np.arange(s.size)).astype(np.int32)
        pts = np.stack([xs, ys], axis=1).reshape(-1, 1, 2)
        cv2.polylines(canvas, [pts], False, (255, 200, 0), 1, cv2.LINE_AA)
    scale = max(0.4, h / 1500)
    for i, line in enumerate(text):
        cv2.putText(canvas, line, (w + 8, int(24 * scale * 1.6) * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale,
                    (255, 255, 255), 1, cv2.LINE_AA)
    return canvas


# ----------------------------------------------------------------------------- command line
def _frames(a):
    """(scene, frames) from a capture directory or a live camera."""
    if a.capture:
        from receiver.io.capture import CaptureError, open_capture

        try:
            cap = open_capture(a.capture)
            frames = []
            for i in range(min(len(cap), a.frames)):
                frames.append(cap.read_frame(i))
        except CaptureError as e:
            raise ProbeError(str(e)) from None
        if not frames:
            raise ProbeError(f"{a.capture}: the capture holds no frames")
        scene = cap.scene
        if a.exposure_us:
            scene = replace(scene, link=scene.link.with_exposure(a.exposure_us))
        return scene, frames
    from receiver.io.cameras.base import CameraError, CameraUnavailable
    from receiver.phy.link import LinkParams
    from receiver.types import SceneInfo

    scene0 = SceneInfo(link=LinkParams(exposure_us=a.exposure_us or 444.0))
    if a.camera == "picamera2":
        from receiver.io.cameras.picamera2_backend import Picamera2Camera

        cam = Picamera2Camera(scene0)
    else:
        from receiver.io.cameras.v4l2 import V4l2Camera

        cam = V4l2Camera(scene0, device=a.device or "/dev/video0")
    try:
        cam.start()
        frames = [cam.read() for _ in range(a.frames)]
        frames = [replace(f, image=np.array(f.image)) for f in frames]  # own the pixels: the camera goes
        scene = cam.scene
    except (CameraError, CameraUnavailable) as e:
        raise ProbeError(str(e)) from None
    finally:
        cam.stop()
    return scene, frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="occ-rx probe", description=__doc__.splitlines()[0],
                                epilog="\n".join(__doc__.splitlines()[2:5]),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--capture", metavar="DIR", help="a capture directory of the LED (occ-rx --record DIR)")
    src.add_argument("--camera", choices=("picamera2", "v4l2"), help="capture from a live camera")
    p.add_argument("--device", default=None, help="V4L2 device (with --camera v4l2)")
    p.add_argument("--frames", type=int, default=10, help="frames to use (default 10)")
    p.add_argument("--exposure-us", type=float, default=None, help="exposure to request (live) or assume")
    p.add_argument("--square-hz", type=float, default=None, help="the LED's square wave frequency in Hz")
    p.add_argument("--packets", action="store_true", help="the LED sends the link's packets instead")
    p.add_argument("--symbol-us", type=float, default=None, help="chip time of the packet stream (with --packets)")
    p.add_argument("--camera-model", default=None, help="camera table entry to check against (e.g. imx219-1080p)")
    p.add_argument("--preview", default="probe-preview.png", help="preview PNG to write (default %(default)s)")
    a = p.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"occ-rx probe: {msg}", file=sys.stderr)
        return EXIT_BAD

    if a.frames < 1:
        return fail("--frames must be at least 1")
    if a.square_hz is not None and not (a.square_hz > 0 and math.isfinite(a.square_hz)):
        return fail(f"--square-hz must be a positive frequency, got {a.square_hz}")
    if a.packets and not a.symbol_us:
        return fail("--packets needs the chip time: --symbol-us US")
    try:
        if a.camera_model:
            from receiver.phy.sensors import SensorError, lookup

            try:
                lookup(a.camera_model)
            except SensorError as e:
                return fail(str(e))
        scene, frames = _frames(a)
        res, signal = probe(frames, scene, square_hz=a.square_hz, symbol_us=a.symbol_us if a.packets else None,
                            camera_model=a.camera_model)
    except ProbeError as e:
        return fail(str(e))
    lines = res.config_lines(a.symbol_us if a.packets else None)
    print(f"# occ-rx probe: {res.frames} frame(s); row period {res.row_period_us:.4f} us "
          f"(spread {res.spread_us:.4f} us), exposure {res.exposure_us:.1f} us ({res.exposure_rows:.2f} rows), "
          f"source columns {res.col0}..{res.col0 + 15}, lit rows {res.lit[0]}..{res.lit[1] - 1}")
    if a.camera_model and not res.camera_model:
        from receiver.phy.sensors import lookup

        print(f"# the camera table's {a.camera_model} says {lookup(a.camera_model).row_period_us} us: not this "
              f"camera mode (or not this square wave frequency)")
    for w in res.warnings():
        print(f"# warning: {w}")
        print(f"occ-rx probe: warning: {w}", file=sys.stderr)
    print("# for /etc/occ-rx/occ-rx.toml:")
    for line in lines:
        print(line)
    img = preview_image(np.asarray(frames[-1].image if frames[-1].image.ndim == 2 else frames[-1].image[..., 1]),
                        res.col0, 16, res.lit, signal,
                        [f"Ts {res.row_period_us:.3f} us", f"exposure {res.exposure_us:.0f} us",
                         f"lit rows {res.lit[0]}-{res.lit[1] - 1}"])
    if not cv2.imwrite(str(a.preview), img):
        return fail(f"cannot write the preview {a.preview}")
    print(f"# preview: {a.preview}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
