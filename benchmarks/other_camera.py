"""The default receiver on captures from a camera model that is not occ-sim.

    .venv-receiver/bin/python benchmarks/other_camera.py [--frames 40] [--snr 20] [--out DIR]
                                                         [--exposures 130,220,...] [--cameras imx219-1080p,...]

occ-sim (``receiver/tools/simulate.py``) shares its exposure integral with the receiver and the
trainer (``receiver/phy/exposure.py``): a fault in that physics would be invisible to every test
made from its frames.  This script renders captures with its own, independent camera, written from
the physics and not from occ-sim, and decodes them with ``occ-rx --replay DIR`` at its defaults
(``--equalizer auto``, self-calibration on), as a user would.  Only the packet framing (the contract,
docs/spec.md section 1) comes from ``receiver.phy.framing``.

The camera, per capture:

- **LED.** Manchester chips at the link's chip time, the transmitter's clock ``--ppm`` off, through
  a first-order optical response (rise and fall time constant ``--led-tau-us``) on a 0.2 µs grid;
  "off" leaks ``--extinction`` of "on".
- **Rolling shutter.** Row ``r`` integrates that light over ``[r Ts, r Ts + t_exp)`` of its frame
  (the running integral of the 0.2 µs grid, read between grid points by linear interpolation);
  frames start every 1/30 s, so the time after the last row is blind.  The declared exposure is the
  true one rounded to whole exposure steps, as picamera2 reports it; the row period is the camera
  table's (``receiver.phy.sensors``).
- **Scene.** A diffuser spanning 5-95 % of the rows (``--source-rows``) and 180 columns, with soft
  edges (a logistic roll-off, 6 pixels from 10 to 90 %: ``--edge-px``) and a radial fall-off to 70 % at its corners, over a textured background
  (smooth random pattern, 2-8 % of the LED's peak).  A white LED on an RGGB Bayer mosaic: the red
  and blue sites see 55 % and 70 % of what the green ones do.
- **Sensor.** Electrons: optical crosstalk of 4 % of a pixel's light to each of its four
  neighbours, shot noise (Poisson), read noise 3 e- rms, a 16 DN black level and 10-bit
  quantisation.  The light level is set so that the SNR in the decoding columns is ``--snr``
  (docs/spec.md's definition: mean(s^2) / sigma^2 in the linear domain, s and sigma^2 in electrons),
  and the gain so that the source's brightest pixel reads 80 % of full scale (``--peak``: above 1 the
  brightest rows clip, as an over-exposed source does).  Off by default: a lens out of focus (a Gaussian
  point spread of ``--blur-px`` pixels before the sensor, which spreads each row's light over its neighbours)
  and read noise common to a whole row (``--row-noise-e``, the banding of column-parallel ADCs), which no
  averaging of columns takes out.
- **ISP.** Black level subtracted, bilinear demosaic (green at red and blue sites = the mean of its
  four neighbours, which mixes adjacent rows), sRGB encoding, 8-bit RGB PNG.

Scoring: ``receiver.tools.scoring`` (docs/spec.md's BER: a missed packet costs half its bits).
Prints one line per capture and a table; ``--out`` keeps the captures and decodes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from receiver.phy.framing import Framing, bits_to_hex, bits_to_str
from receiver.phy.sensors import SENSORS
from receiver.tools.scoring import score_files

DT_US = 0.2  # the LED waveform's time grid
CHIP_US = 94.5
FPS = 30.0
WIDTH = 160  # stored columns (crop_x says where they sit); the diffuser spans 180 of the sensor's
FULL_WELL_DN = 1023
BLACK_DN = 16


# The Raspberry Pi's default tone curve (libcamera's IMX219 tuning, rpi.contrast gamma_curve), a few of its
# points (linear in, encoded out), as the Pi's ISP applies it unless the tuning is changed
PI_DEFAULT = np.array([(0.0, 0.0), (1 / 64, 0.0769), (1 / 32, 0.1425), (1 / 16, 0.2336), (1 / 8, 0.3928),
                       (1 / 4, 0.6202), (1 / 2, 0.8374), (3 / 4, 0.9336), (1.0, 1.0)])
TONES = ("srgb", "rec709", "gamma2.2", "pi-default")


def _tone(x: np.ndarray, tone: str) -> np.ndarray:
    """Linear light 0..1 to the encoded 0..1 of transfer curve ``tone`` (TONES)."""
    if tone == "srgb":
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    if tone == "rec709":  # ITU-R BT.709's camera curve, what many webcams apply
        return np.where(x < 0.018, 4.5 * x, 1.099 * np.power(x, 0.45) - 0.099)
    if tone == "gamma2.2":
        return np.power(x, 1 / 2.2)
    if tone == "pi-default":
        return np.interp(x, PI_DEFAULT[:, 0], PI_DEFAULT[:, 1])
    raise ValueError(f"unknown tone curve {tone!r} (one of {', '.join(TONES)})")


class OtherCamera:
    """One capture's camera and transmitter (see the module docstring)."""

    def __init__(self, row_period_us: float, exposure_us: float, exposure_step_us: float, snr_db: float,
                 framing: Framing, seed: int, height: int = 1080, ppm: float = 40.0, led_tau_us: float = 2.0,
                 extinction: float = 0.06, crosstalk: float = 0.04, mosaic: bool = True,
                 declared_off: float | None = None, texture: float = 0.06,
                 source_rows: tuple[float, float] = (0.05, 0.95), edge_px: float = 6.0, flicker: float = 0.0,
                 flicker_hz: float = 100.0, peak: float = 0.8,
                 led_rgb: tuple[float, float, float] = (0.55, 1.0, 0.70), blur_px: float = 0.0,
                 row_noise_e: float = 0.0, source_cols: float = 180.0, jpeg_quality: int = 0,
                 tone: str = "srgb", lamp: float = 0.0, shake_px: float = 0.0):
        self.ts = row_period_us
        # a hand-held or vibrating camera: the scene moves on the sensor by up to this many pixels each way, a new
        # whole-pixel offset each frame (the rows' timing is the sensor's: the LED's light per row does not move)
        self.shake_px = shake_px
        # a steady lamp beside the source (another diffuser 160 columns wide, 40 to its right), this many times
        # the LED's "on" light (0: none); the stored frames are then 400 columns wide
        self.lamp = lamp
        self.width = WIDTH + (240 if lamp else 0)
        self.tone = tone  # the ISP's transfer curve; the capture always declares sRGB (a camera's curve unknown)
        self.jpeg_quality = jpeg_quality  # a webcam's MJPG: each frame through JPEG at this quality (0: off)
        self.source_cols = source_cols  # the diffuser's width in columns (a small source far away: a few)
        self.blur_px = blur_px  # the lens's point spread, a Gaussian's sigma in pixels (0: in focus)
        self.row_noise_e = row_noise_e  # read noise common to a whole row (horizontal banding), e- rms
        # the LED's light on the red, green and blue sites, the brightest 1 (a white LED by default; a red one
        # is e.g. 1, 0.15, 0.05): the peak is set on the brightest site, as a user exposes for what clips first
        top = max(led_rgb)
        self.led_rgb = tuple(float(c) / top for c in led_rgb)
        self.peak = peak  # the LED's brightest pixel as a share of full scale (above 1 it clips)
        self.flicker, self.flicker_hz = flicker, flicker_hz  # the ambient light's mains flicker: depth, rate
        self.source_rows = source_rows  # the diffuser's top and bottom, shares of the frame's height
        self.edge_px = edge_px  # its edges' roll-off, 10 % to 90 %, in pixels (0: hard edges)
        # the sensor integrates whole exposure steps, and reports that (picamera2); ``declared_off``: the
        # declared exposure is instead the requested one times (1 + declared_off), the true one unrounded
        steps = max(exposure_step_us, round(exposure_us / exposure_step_us) * exposure_step_us)
        self.exp = steps if declared_off is None else exposure_us
        self.declared = steps if declared_off is None else exposure_us * (1.0 + declared_off)
        self.crosstalk = crosstalk
        self.texture = texture
        self.mosaic = mosaic
        self.h = height
        self.framing = framing
        self.rng = np.random.default_rng(seed)
        self.chip = CHIP_US * (1.0 - ppm * 1e-6)  # the transmitter's clock runs fast by ppm
        self.tau = led_tau_us
        self.ext = extinction
        self.payloads = [self.rng.integers(0, 2, framing.data_bits) for _ in range(8)]
        stream = np.concatenate([framing.packet_chips(p) for p in self.payloads])
        self.stream = stream.astype(np.float64)
        self.packet_us = framing.chips * self.chip
        self.t0 = float(self.rng.uniform(0, self.packet_us * len(self.payloads)))  # where the cycle starts
        self.crop_x = 880
        self._scene()
        self._set_light(snr_db)

    # -- the scene -----------------------------------------------------------------------------
    def _scene(self) -> None:
        h, w = self.h, self.width
        cx = WIDTH / 2  # the source's middle column (the crop's middle, without a lamp)
        rows = np.arange(h)[:, None]
        cols = np.arange(w)[None, :]
        top, bottom = self.source_rows[0] * h, self.source_rows[1] * h
        left, right = cx - self.source_cols / 2, cx + self.source_cols / 2
        soft = self.edge_px / 4.4  # logistic scale: 10 % to 90 % over edge_px pixels

        def edge(x, a, b):
            if soft <= 0:
                return ((x >= a) & (x < b)).astype(np.float64)
            return 1.0 / (1.0 + np.exp(-(x - a) / soft)) / (1.0 + np.exp((x - b) / soft))

        cover = edge(rows, top, bottom) * edge(cols, left, right)
        u = (rows - (top + bottom) / 2) / max((bottom - top) / 2, 1.0)
        v = (cols - cx) / (self.source_cols / 2)
        self.source = cover * (1.0 - 0.15 * (u * u + v * v))  # 70 % at the corners
        self.lamp_cover = edge(rows, top, bottom) * edge(cols, WIDTH + 40, WIDTH + 200) if self.lamp else None
        noise = self.rng.standard_normal((h // 24 + 2, w // 24 + 2))
        tex = cv2.resize(noise, (w + 48, h + 48), interpolation=cv2.INTER_CUBIC)[:h, :w]
        tex = (tex - tex.min()) / max(np.ptp(tex), 1e-9)
        self.background = 0.02 + self.texture * tex
        # RGGB mosaic: which colour each site sees, and how much of the LED it collects
        site = np.zeros((h, w), np.int8)  # 0 R, 1 G, 2 B
        site[0::2, 1::2] = 1
        site[1::2, 0::2] = 1
        site[1::2, 1::2] = 2
        self.site = site
        self.led_gain = np.choose(site, list(self.led_rgb)) if self.mosaic else np.ones((h, w))
        # the SNR's columns: 16 in the middle, or the source's own where it is narrower (a pixel's SNR on it)
        half = max(1, min(8, int(self.source_cols // 2)))
        self.decoding = slice(int(cx) - half, int(cx) + half)

    # -- light ---------------------------------------------------------------------------------
    def row_light(self, k: int) -> np.ndarray:
        """The LED's light (extinction .. 1) integrated over each row's exposure in frame ``k``, / t_exp."""
        tau0 = k * 1e6 / FPS
        # first-order LED response y' = (drive - y) / tau, exact for a drive held over each grid step:
        # y[n] = a y[n-1] + (1 - a) drive[n], written as a convolution with a kernel 12 tau long, which
        # needs the drive from 12 tau before the first row
        a = math.exp(-DT_US / self.tau)
        kern = (1.0 - a) * a ** np.arange(max(1, int(12 * self.tau / DT_US)))
        t = np.arange(tau0 - (kern.size + 1) * DT_US, tau0 + (self.h - 1) * self.ts + self.exp + DT_US, DT_US)
        j = np.floor((t - self.t0) / self.chip).astype(np.int64) % self.stream.size
        drive = self.ext + (1.0 - self.ext) * self.stream[j]
        y = np.convolve(drive, kern)[: drive.size]  # its first kernel's length is not read by any row
        cum = np.concatenate([[0.0], np.cumsum(y) * DT_US])
        grid = np.concatenate([[t[0]], t + DT_US])
        start = tau0 + np.arange(self.h) * self.ts
        return (np.interp(start + self.exp, grid, cum) - np.interp(start, grid, cum)) / self.exp

    def electrons(self, k: int, flux: float) -> np.ndarray:
        """Noiseless electrons of every site, crosstalk included, for ``flux`` electrons at the LED's peak."""
        dy, dx = self.shake(k)
        source = np.roll(self.source, (dy, dx), axis=(0, 1)) if dy or dx else self.source
        led = self.row_light(k)[:, None] * source * self.led_gain
        if self.lamp_cover is not None:
            led = led + self.lamp * np.roll(self.lamp_cover, (dy, dx), axis=(0, 1)) * self.led_gain
        background = np.roll(self.background, (dy, dx), axis=(0, 1)) if dy or dx else self.background
        if self.flicker:  # 1 + m sin(w t), averaged over each row's exposure
            w = 2 * math.pi * self.flicker_hz * 1e-6
            start = k * 1e6 / FPS + np.arange(self.h) * self.ts
            mean = (np.cos(w * start) - np.cos(w * (start + self.exp))) / (w * self.exp)
            background = background * (1.0 + self.flicker * mean)[:, None]
        e = flux * (led + background)
        if self.blur_px > 0:  # an out-of-focus lens: the image through a Gaussian point spread, before the sensor
            e = cv2.GaussianBlur(e, (0, 0), self.blur_px, borderType=cv2.BORDER_REFLECT)
        ct = self.crosstalk
        pad = np.pad(e, 1, mode="edge")
        return (1 - 4 * ct) * e + ct * (pad[:-2, 1:-1] + pad[2:, 1:-1] + pad[1:-1, :-2] + pad[1:-1, 2:])

    def shake(self, k: int) -> tuple[int, int]:
        """Frame ``k``'s offset of the scene on the sensor, rows and columns (0, 0 without ``shake_px``)."""
        if not self.shake_px:
            return 0, 0
        r = int(self.shake_px)
        g = np.random.default_rng([int(self.t0 * 1000) % 2**31, k])  # the capture's own, the same for every call
        return int(g.integers(-r, r + 1)), int(g.integers(-r, r + 1))

    def _set_light(self, snr_db: float) -> None:
        """The flux that gives the decoding columns ``snr_db`` (mean(s^2) / mean(s + read^2) = target)."""
        self.read_e = 3.0
        unit = self.electrons(0, 1.0)[:, self.decoding]
        unit = unit[unit > 0.5 * unit.max()]
        target = 10 ** (snr_db / 10)
        m2, m1 = float(np.mean(unit**2)), float(np.mean(unit))
        # m2 f^2 = target (m1 f + read^2)
        self.flux = (target * m1 + math.sqrt((target * m1) ** 2 + 4 * m2 * target * self.read_e**2)) / (2 * m2)
        peak_e = self.flux * 1.1
        self.gain = (FULL_WELL_DN - BLACK_DN) * self.peak / peak_e  # DN per electron: the peak at ``peak`` of full scale

    # -- a frame -------------------------------------------------------------------------------
    def frame(self, k: int) -> np.ndarray:
        e = self.electrons(k, self.flux)
        e = self.rng.poisson(np.maximum(e, 0.0)).astype(np.float64) + self.rng.normal(0.0, self.read_e, e.shape)
        if self.row_noise_e > 0:  # the row's own offset, shared by all its pixels (a column-parallel ADC's banding)
            e += self.rng.normal(0.0, self.row_noise_e, (e.shape[0], 1))
        raw = np.clip(np.rint(e * self.gain + BLACK_DN), 0, FULL_WELL_DN)
        lin = np.clip((raw - BLACK_DN) / (FULL_WELL_DN - BLACK_DN), 0.0, 1.0)
        rgb = self._demosaic(lin) if self.mosaic else np.repeat(lin[..., None], 3, axis=2)
        return np.clip(np.rint(_tone(rgb, self.tone) * 255), 0, 255).astype(np.uint8)

    def _demosaic(self, m: np.ndarray) -> np.ndarray:
        """Bilinear demosaic of an RGGB mosaic to (H, W, 3) RGB."""
        out = np.zeros(m.shape + (3,))
        for c in range(3):
            mask = (self.site == c).astype(np.float64)
            k = np.array([[0.25, 0.5, 0.25], [0.5, 1.0, 0.5], [0.25, 0.5, 0.25]]) if c != 1 else \
                np.array([[0.0, 0.25, 0.0], [0.25, 1.0, 0.25], [0.0, 0.25, 0.0]])
            num = cv2.filter2D(m * mask, -1, k, borderType=cv2.BORDER_REFLECT)
            den = cv2.filter2D(mask, -1, k, borderType=cv2.BORDER_REFLECT)
            out[..., c] = num / den
        return out

    # -- truth ---------------------------------------------------------------------------------
    def lit_rows(self) -> tuple[float, float]:
        margin = max(3.0, self.edge_px / 2)  # rows that hold at least about 90 % of the light
        return self.source_rows[0] * self.h + margin, self.source_rows[1] * self.h - margin

    def truth(self, k: int) -> list[dict]:
        """Packets wholly inside frame ``k``'s lit rows (docs/spec.md section 2)."""
        tau0 = k * 1e6 / FPS
        a, b = self.lit_rows()
        a, b = a + self.shake(k)[0], b + self.shake(k)[0]  # the source moved with the scene
        rows = self.packet_us / self.ts
        p = math.ceil((tau0 + a * self.ts - self.t0) / self.packet_us - 1e-9)
        out = []
        while True:
            row = (self.t0 + p * self.packet_us - tau0) / self.ts
            if row + rows > b:
                return out
            if row >= a:
                bits = self.payloads[p % len(self.payloads)]
                out.append({"frame": k, "row": round(row, 3), "data_bits": bits_to_str(bits),
                            "data_hex": bits_to_hex(bits)})
            p += 1

    def write(self, out: Path, n_frames: int, camera: str) -> None:
        out.mkdir(parents=True, exist_ok=True)
        names = []
        packets = []
        for k in range(n_frames):
            name = f"frame_{k:06d}.png"
            bgr = self.frame(k)[..., ::-1]  # OpenCV writes BGR
            if self.jpeg_quality:  # through a webcam's MJPG (OpenCV's default 4:2:0 chroma), stored losslessly
                ok, jpg = cv2.imencode(".jpg", np.ascontiguousarray(bgr), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
                bgr = cv2.imdecode(jpg, cv2.IMREAD_COLOR)
            cv2.imwrite(str(out / name), bgr)
            names.append(name)
            packets += self.truth(k)
        meta = {"format": "occ-capture/1", "width": self.width, "height": self.h, "row_period_us": self.ts,
                "exposure_us": round(self.declared, 3), "symbol_us": CHIP_US, "fps": FPS, "gamma": "srgb",
                "black_level": 0, "bit_depth": 8, "channel": "green", "crop_x": self.crop_x, "crop_y": 0,
                "framing": self.framing.to_dict(), "frames": names, "camera_model": camera,
                "timestamps_ns": [int(round(k * 1e9 / FPS)) for k in range(n_frames)],
                "made_by": "benchmarks/other_camera.py (not occ-sim)"}
        (out / "capture.json").write_text(json.dumps(meta, indent=1))
        (out / "truth.json").write_text(json.dumps({
            "framing": self.framing.to_dict(), "packets": packets, "frames": n_frames,
            "payloads": [bits_to_str(p) for p in self.payloads], "true_exposure_us": self.exp,
            "declared_exposure_us": self.declared, "row_convention":
            "row = (start of the header's first chip - start of row 0's exposure) / Ts"}, indent=1))


def decode(capture: Path, extra: list[str]) -> tuple[Path, float, list[str]]:
    """``occ-rx --replay capture`` at its defaults; returns the JSON-lines file, seconds, and the log."""
    out = capture / "decoded.jsonl"
    t = time.perf_counter()
    with open(out, "w") as f:
        p = subprocess.run([sys.executable, "-m", "receiver.service.cli", "--replay", str(capture),
                            "--log-level", "info", *extra], stdout=f, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        raise SystemExit(f"occ-rx failed on {capture}:\n{p.stderr[-2000:]}")
    return out, time.perf_counter() - t, p.stderr.splitlines()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--snr", type=float, default=20.0, help="camera-domain SNR in dB (docs/spec.md)")
    ap.add_argument("--exposures", default="130,220,310,380,470,560,650,720,800", help="true exposures, µs")
    ap.add_argument("--cameras", default="imx219-1080p,imx477-2028x1080,imx708-1080p",
                    help="camera table entries (receiver.phy.sensors) giving the row period and exposure step")
    ap.add_argument("--data-bits", type=int, default=18)
    ap.add_argument("--out", type=Path, help="keep the captures and decodes here")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--seeds", type=int, default=1, help="captures per point, each with its own seed")
    ap.add_argument("--crosstalk", type=float, default=0.04, help="share of a pixel's light on each neighbour")
    ap.add_argument("--no-mosaic", action="store_true", help="a monochrome sensor: no Bayer mosaic, no demosaic")
    ap.add_argument("--led-rgb", default="0.55,1,0.7",
                    help="the LED's light on the red, green and blue sites, R,G,B (default: a white LED; a red "
                         "one: 1,0.15,0.05); the brightest site's peak is --peak")
    ap.add_argument("--declared-off", type=float, help="declared exposure = true x (1 + this), the true one "
                    "not rounded to whole steps (default: both the true one rounded to whole steps)")
    ap.add_argument("--flicker", type=float, default=0.0,
                    help="the ambient light's mains flicker: its depth (0: steady, 1: full), at --flicker-hz")
    ap.add_argument("--flicker-hz", type=float, default=100.0, help="the flicker's rate (100 Hz: 50 Hz mains)")
    ap.add_argument("--texture", type=float, default=0.06,
                    help="the background's texture: its range over the frame, a share of the LED's peak")
    ap.add_argument("--led-tau-us", type=float, default=2.0, help="the LED's rise and fall time constant")
    ap.add_argument("--ppm", type=float, default=40.0, help="the transmitter's clock runs fast by this much")
    ap.add_argument("--extinction", type=float, default=0.06, help="the LED's light when off, a share of on")
    ap.add_argument("--source-rows", default="0.05,0.95",
                    help="the diffuser's top and bottom, shares of the frame's height")
    ap.add_argument("--edge-px", type=float, default=6.0,
                    help="the diffuser's edges' roll-off, 10 %% to 90 %%, in pixels (0: hard edges)")
    ap.add_argument("--peak", type=float, default=0.8,
                    help="the LED's brightest pixel as a share of the sensor's full scale; above 1 the brightest "
                    "rows clip, as an over-exposed source does (the SNR is still set before clipping)")
    ap.add_argument("--blur-px", type=float, default=0.0,
                    help="an out-of-focus lens: a Gaussian point spread of this sigma, in pixels (0: in focus); "
                    "it spreads each row's light over its neighbours, on top of the exposure's smearing")
    ap.add_argument("--row-noise-e", type=float, default=0.0,
                    help="read noise common to a whole row (horizontal banding), e- rms; averaging columns does "
                    "not lower it (the SNR is set without it)")
    ap.add_argument("--source-cols", type=float, default=180.0,
                    help="the diffuser's width in columns (default 180, wider than the stored 160; a small source "
                         "far away: a few). Under 16 the ROI's 16 columns hold background too, and the SNR is set "
                         "on the source's own middle columns")
    ap.add_argument("--jpeg-quality", type=int, default=0,
                    help="pass each frame through JPEG at this quality (a USB webcam's MJPG, 4:2:0 chroma; 0: off); "
                         "the frames are still stored as PNG")
    ap.add_argument("--tone", choices=TONES, default="srgb",
                    help="the ISP's transfer curve (default srgb); the capture declares sRGB whatever it is, as a "
                         "user who does not know the camera's curve would")
    ap.add_argument("--lamp", type=float, default=0.0,
                    help="a steady lamp beside the source: another diffuser, this many times the LED's 'on' light "
                         "(0: none); the frames are then 400 columns wide")
    ap.add_argument("--shake-px", type=float, default=0.0,
                    help="a hand-held or vibrating camera: the scene moves by up to this many whole pixels each way, "
                         "a new offset each frame (0: still)")
    ap.add_argument("--equalizer", help="pass --equalizer to occ-rx (default: its own, auto)")
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args(argv)
    framing = Framing(data_bits=a.data_bits)
    try:
        led_rgb = tuple(float(x) for x in a.led_rgb.split(","))
    except ValueError:
        led_rgb = ()
    if len(led_rgb) != 3 or min(led_rgb) < 0 or max(led_rgb) <= 0:
        ap.error(f"--led-rgb wants R,G,B, three shares of light, not all 0, got {a.led_rgb!r}")
    source_rows = tuple(float(x) for x in a.source_rows.split(","))
    if len(source_rows) != 2 or not 0.0 <= source_rows[0] < source_rows[1] <= 1.0:
        ap.error(f"--source-rows wants TOP,BOTTOM with 0 <= TOP < BOTTOM <= 1, got {a.source_rows!r}")
    root = a.out or Path(tempfile.mkdtemp(prefix="other-camera-"))
    print(f"# {platform.machine()} {platform.system()}, {os.cpu_count()} CPUs, python {platform.python_version()}; "
          f"{a.frames} frames a capture, {a.snr:g} dB, {a.data_bits}-bit packets; captures in {root}", flush=True)
    rows = []
    exposures = [float(e) for e in a.exposures.split(",")]
    for (ci, cam), (ei, exp), si in itertools.product(enumerate(a.cameras.split(",")), enumerate(exposures),
                                                      range(a.seeds)):
        mode = SENSORS[cam]
        oc = OtherCamera(mode.row_period_us, exp, mode.exposure_step_us, a.snr, framing,
                         seed=a.seed + 100 * ci + ei + 10_000 * si, height=1080, crosstalk=a.crosstalk,
                         mosaic=not a.no_mosaic, declared_off=a.declared_off, texture=a.texture,
                         flicker=a.flicker, flicker_hz=a.flicker_hz,
                         led_tau_us=a.led_tau_us, ppm=a.ppm, extinction=a.extinction,
                         source_rows=source_rows, edge_px=a.edge_px, peak=a.peak, source_cols=a.source_cols,
                         jpeg_quality=a.jpeg_quality, tone=a.tone, lamp=a.lamp, shake_px=a.shake_px,
                         led_rgb=led_rgb, blur_px=a.blur_px, row_noise_e=a.row_noise_e)
        d = root / f"{cam}_{int(exp)}us_s{si}"
        oc.write(d, a.frames, cam)
        out, secs, log = decode(d, ["--equalizer", a.equalizer] if a.equalizer else [])
        s = score_files(d, out)
        chosen = [m.group(1) for ln in log for m in [re.search(r"auto: .*?: (\S+) holds", ln)] if m]
        row = {"camera": cam, "seed": si, "row_period_us": round(mode.row_period_us, 3), "exposure_us": exp,
               "true_us": round(oc.exp, 1), "declared_us": round(oc.declared, 1), "esr": round(oc.exp / CHIP_US, 2),
               "bits": s.bits, "errors": s.errors, "ber": s.ber, "packets": s.packets, "missed": s.missed,
               "false": s.false_packets, "chosen": chosen, "seconds": round(secs, 1)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print()
    print("| camera | exposure µs (true / declared) | ESR | BER (errors / bits) | missed | false | auto chose |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['camera']} | {r['true_us']:g} / {r['declared_us']:g} | {r['esr']} | "
              f"{r['ber']:.2e} ({r['errors']} / {r['bits']}) | {r['missed']} | {r['false']} | {', '.join(r['chosen'])} |")
    bad = [r for r in rows if r["ber"] > 1e-3 or r["false"]]
    print(f"\n{len(rows) - len(bad)} of {len(rows)} captures at BER <= 1e-3 with no false packet")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
