"""Full-frame rolling-shutter capture simulator (``occ-sim OUT_DIR``).

numpy + cv2 only, so ``occ-rx bench`` can synthesise frames on a Pi without torch.

The scene
    A transmitter cycles a list of packets back to back (random payloads from the seed, or
    given ones), optionally with its clock off by ``tx_ppm``.  Frame ``k`` starts at ``k / fps``
    (the rest of the frame period is blind time); stored row ``i`` integrates the LED over
    ``[t_k + (crop_y + i) Ts, ... + t_exp)`` -- computed by :func:`receiver.phy.exposure.integrate_rows`,
    the one place the physics lives.  The source lights a band of rows (default: the middle 3/4
    of the sensor) and of columns, with a smooth quadratic fall-off of its light in both
    directions, over a dim background; the LED's off level is ``extinction`` (not zero).  The
    camera adds read + shot noise in its linear domain, applies its gamma (sRGB, a power law or
    none) and quantises to 8/10/12/16 bits (or keeps float32).  The signal sits in one colour
    plane (or a gray plane); the other planes hold scaled copies with their own noise.

SNR (docs/spec.md section 1, camera domain)
    ``s`` = noiseless linear pixel values in the decoding columns (the 16 columns at the source's
    centre over its lit rows, DC included); the noise variance averaged over those pixels is
    ``mean(s^2) / 10^(snr/10)``, split into read noise (constant variance) and shot noise
    (variance proportional to the pixel's light) by ``shot_fraction``.  The noise parameters are
    calibrated once per capture on frame 0 of the transmitting scene, so a "nothing transmitted"
    capture has the same noise as a transmitting one.  Gamma quantisation and clipping at 0 and
    full scale add to this (negligible at 16 bits and at the default levels).

Truth (docs/spec.md section 2)
    ``row`` = (start of the header's first chip - start of stored row 0's exposure) / Ts.  A
    packet is listed when all its chips fall inside the frame's lit rows (continuous row
    coordinates ``[lit_top, lit_bottom)``, clipped to the stored frame).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from receiver.phy import exposure
from receiver.io.capture import CaptureWriter, write_truth
from receiver.phy.framing import Framing, bits_to_hex, bits_to_str
from receiver.phy.gamma import check_gamma, decode_gamma, encode_gamma, parse_gamma
from receiver.phy.link import LinkParams
from receiver.types import Frame, SceneInfo

TRANSMIT_MODES = ("data", "on", "off")
CHANNELS = ("red", "green", "blue", "gray")
_PLANE = {"red": 0, "green": 1, "blue": 2}
DECODING_COLUMNS = 16
_N_QUANTILES = 65536


@lru_cache(maxsize=1)
def _normal_quantiles() -> np.ndarray:
    """Standard normal quantiles at the midpoints of 65,536 equal-probability bins."""
    z = np.linspace(-8.0, 8.0, 160001)
    cdf = 0.5 * (1.0 + np.array([math.erf(v / math.sqrt(2.0)) for v in z]))
    q = (np.arange(_N_QUANTILES) + 0.5) / _N_QUANTILES
    return np.interp(q, cdf, z)


class SimError(ValueError):
    """A simulator configuration that cannot describe a scene."""


# encode_gamma / decode_gamma: receiver.phy.gamma (imported above, so receiver.tools.simulate still offers them)


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class SimConfig:
    """Everything that makes a simulated capture.  Defaults: the paper's link (docs/spec.md section 1)."""

    link: LinkParams = field(default_factory=LinkParams)  # the TRUE timing
    framing: Framing = field(default_factory=Framing)
    width: int = 1920  # sensor size
    height: int = 1080
    fps: float = 30.0
    snr_db: float | None = 20.0  # camera-domain SNR; None = noiseless
    shot_fraction: float = 0.5  # share of the noise variance that is shot noise
    gamma: str | float = "srgb"  # "srgb", power g (pixel = linear**(1/g)), 1.0 = linear
    bit_depth: int = 8  # 8, 10, 12 or 16 (uint8 up to 8 bits, uint16 above)
    float_frames: bool = False  # float32 frames 0..1 (NPY only) instead of integers
    channel: str = "green"  # plane carrying the signal; "gray" = single-plane frames
    other_planes: float = 0.35  # relative level of the signal's copies in the other planes
    source_rows: tuple[float, float] = (0.125, 0.875)  # lit rows, fractions of the sensor height
    source_x: float = 0.42  # centre of the lit column band, fraction of the sensor width
    source_width: int = 160  # width of the lit column band (pixels)
    falloff_v: float = 0.35  # relative loss of light at the top/bottom edge of the lit rows
    falloff_h: float = 0.5  # relative loss at the left/right edge of the column band
    peak: float = 0.7  # linear level of the LED on, at the source's centre
    background: float = 0.03  # linear level of the dim background
    extinction: float = 0.05  # LED off level relative to on (0 = ideal)
    declared_exposure_us: float | None = None  # written to capture.json; None = the true one
    transmit: str = "data"  # "data", or nothing transmitted: "on" (steady on) / "off" (dark)
    payloads: tuple[str, ...] | None = None  # data bits of the packets to cycle; None = random
    n_random_packets: int = 8  # how many random payloads the cycle holds
    tx_ppm: float = 0.0  # transmitter clock offset (positive: chips shorter)
    tx_phase_us: float | None = None  # where the cycle starts at t = 0; None = random
    crop_x: int = 0  # stored frames' position in the sensor
    crop_y: int = 0
    crop_width: int | None = None  # None = up to the sensor's edge
    crop_height: int | None = None
    seed: int = 0
    camera_model: str | None = None  # camera table entry written to capture.json (informational)

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise SimError(msg)

        if self.width <= 0 or self.height <= 0:
            bad(f"sensor size must be positive, got {self.width}x{self.height}")
        if not (self.fps > 0 and math.isfinite(self.fps)):
            bad(f"fps must be positive, got {self.fps}")
        readout = self.height * self.link.row_period_us
        if readout > 1e6 / self.fps + 1e-6:
            bad(f"a {self.height}-row readout takes {readout:.0f} us, longer than a frame at {self.fps} fps")
        if self.snr_db is not None and not math.isfinite(self.snr_db):
            bad(f"snr_db must be finite or None, got {self.snr_db}")
        if not 0.0 <= self.shot_fraction <= 1.0:
            bad(f"shot_fraction must be in [0, 1], got {self.shot_fraction}")
        try:
            check_gamma(self.gamma)
        except ValueError as exc:
            bad(str(exc))
        if self.bit_depth not in (8, 10, 12, 16):
            bad(f"bit_depth must be 8, 10, 12 or 16, got {self.bit_depth}")
        if self.channel not in CHANNELS:
            bad(f"channel must be one of {CHANNELS}, got {self.channel!r}")
        top, bottom = self.source_rows
        if not 0.0 <= top < bottom <= 1.0:
            bad(f"source_rows must be fractions 0 <= top < bottom <= 1, got {self.source_rows}")
        if not 0.0 <= self.source_x <= 1.0:
            bad(f"source_x must be a fraction of the width, got {self.source_x}")
        if self.source_width < 1:
            bad(f"source_width must be at least 1 pixel, got {self.source_width}")
        for name in ("falloff_v", "falloff_h", "extinction"):
            if not 0.0 <= getattr(self, name) < 1.0:
                bad(f"{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 < self.peak <= 1.0:
            bad(f"peak must be in (0, 1], got {self.peak}")
        if not 0.0 <= self.background < 1.0:
            bad(f"background must be in [0, 1), got {self.background}")
        if self.transmit not in TRANSMIT_MODES:
            bad(f"transmit must be one of {TRANSMIT_MODES}, got {self.transmit!r}")
        if self.payloads is not None:
            if len(self.payloads) == 0:
                bad("payloads must not be empty (use None for random payloads)")
            for p in self.payloads:
                if not isinstance(p, str) or len(p) != self.framing.data_bits or set(p) - {"0", "1"}:
                    bad(f"payload {p!r} must be {self.framing.data_bits} characters of 0 and 1")
        if self.n_random_packets < 1:
            bad("n_random_packets must be at least 1")
        if abs(self.tx_ppm) >= 1e5:
            bad(f"tx_ppm={self.tx_ppm} is absurd")
        if self.declared_exposure_us is not None and not self.declared_exposure_us > 0:
            bad(f"declared_exposure_us must be positive, got {self.declared_exposure_us}")
        if self.crop_x < 0 or self.crop_y < 0 or self.crop_x >= self.width or self.crop_y >= self.height:
            bad(f"crop origin ({self.crop_x}, {self.crop_y}) lies outside the {self.width}x{self.height} sensor")
        if self.out_width < 1 or self.crop_x + self.out_width > self.width:
            bad(f"crop_width={self.crop_width} at crop_x={self.crop_x} does not fit the sensor width {self.width}")
        if self.out_height < 1 or self.crop_y + self.out_height > self.height:
            bad(f"crop_height={self.crop_height} at crop_y={self.crop_y} does not fit the sensor height {self.height}")

    # -- derived -----------------------------------------------------------
    @property
    def out_width(self) -> int:
        return self.crop_width if self.crop_width is not None else self.width - self.crop_x

    @property
    def out_height(self) -> int:
        return self.crop_height if self.crop_height is not None else self.height - self.crop_y

    @property
    def source_center_col(self) -> int:
        """Sensor column at the source's centre."""
        return int(round(self.source_x * (self.width - 1)))

    @property
    def lit_rows_sensor(self) -> tuple[int, int]:
        top, bottom = self.source_rows
        return int(round(top * self.height)), int(round(bottom * self.height))

    @property
    def declared_exposure(self) -> float:
        return self.link.exposure_us if self.declared_exposure_us is None else float(self.declared_exposure_us)

    @property
    def dtype(self) -> np.dtype:
        if self.float_frames:
            return np.dtype(np.float32)
        return np.dtype(np.uint8 if self.bit_depth <= 8 else np.uint16)

    def scene(self) -> SceneInfo:
        """What ``capture.json`` says: the declared exposure, the stored frames' size."""
        return SceneInfo(link=self.link.with_exposure(self.declared_exposure), width=self.out_width,
                         height=self.out_height, fps=self.fps, gamma=self.gamma, black_level=0.0,
                         bit_depth=self.bit_depth, channel=self.channel, crop_x=self.crop_x,
                         crop_y=self.crop_y, framing=self.framing, camera_model=self.camera_model)

    def keep_columns(self, n: int) -> "SimConfig":
        """The same scene cropped to ``n`` columns centred on the source (full height)."""
        x0 = min(max(0, self.source_center_col - n // 2), self.width - n)
        return replace(self, crop_x=x0, crop_width=n)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["link"] = self.link.to_dict()
        d["framing"] = self.framing.to_dict()
        d["payloads"] = list(self.payloads) if self.payloads is not None else None
        d["source_rows"] = list(self.source_rows)
        return d


# --------------------------------------------------------------------------- the simulator
class Simulator:
    """Renders the frames and the truth of one :class:`SimConfig` (stateless per frame)."""

    def __init__(self, cfg: SimConfig):
        self.cfg = cfg
        fr = cfg.framing
        rng = np.random.default_rng([cfg.seed, 1])
        if cfg.payloads is not None:
            self.payloads = [np.frombuffer(p.encode(), np.uint8) - ord("0") for p in cfg.payloads]
        else:
            self.payloads = [rng.integers(0, 2, fr.data_bits, dtype=np.uint8) for _ in range(cfg.n_random_packets)]
        self.packet_chips = fr.chips
        self.stream = np.concatenate([fr.packet_chips(p) for p in self.payloads]).astype(np.float64)
        self.chip_us = cfg.link.symbol_us / (1.0 + cfg.tx_ppm * 1e-6)
        cycle_us = self.stream.size * self.chip_us
        phase = rng.uniform(0.0, cycle_us) if cfg.tx_phase_us is None else float(cfg.tx_phase_us)
        self.t0_us = -phase  # the cycle's first chip begins here

        ts = cfg.link.row_period_us
        self.ts = ts
        h, w = cfg.out_height, cfg.out_width
        top, bottom = cfg.lit_rows_sensor
        self.lit_rows = (min(max(top - cfg.crop_y, 0), h), min(max(bottom - cfg.crop_y, 0), h))
        y = np.arange(h) + cfg.crop_y + 0.5
        half = (bottom - top) / 2
        u = (y - (top + bottom) / 2) / half
        self.row_profile = np.where(np.abs(u) <= 1.0, 1.0 - cfg.falloff_v * u**2, 0.0)
        self.row_profile[(y < top) | (y >= bottom)] = 0.0
        cx = cfg.source_center_col + 0.5
        x = np.arange(w) + cfg.crop_x + 0.5
        uh = (x - cx) / (cfg.source_width / 2)
        self.col_profile = np.where(np.abs(uh) <= 1.0, cfg.peak * (1.0 - cfg.falloff_h * uh**2), 0.0)
        c0 = cfg.source_center_col - DECODING_COLUMNS // 2 - cfg.crop_x
        self.decoding_cols = (max(c0, 0), min(c0 + DECODING_COLUMNS, w))
        nz_r, nz_c = np.flatnonzero(self.row_profile), np.flatnonzero(self.col_profile)
        self._box = ((int(nz_r[0]), int(nz_r[-1]) + 1) if nz_r.size else (0, 0),
                     (int(nz_c[0]), int(nz_c[-1]) + 1) if nz_c.size else (0, 0))
        self._luts: dict[float, np.ndarray] = {}
        self.read_var = 0.0
        self.shot_k = 0.0
        self.sigma2 = 0.0  # mean noise variance over the decoding pixels (camera domain)
        self.noise_scale = 1.0
        if cfg.snr_db is not None:
            self._calibrate_noise(cfg.snr_db)

    def _calibrate_noise(self, snr_db: float) -> None:
        """Set read and shot noise so that frame 0's decoding pixels have the SNR ``snr_db``.

        The target is the SNR one measures on the delivered frame (invert the gamma, compare with
        the noiseless light), so clipping at 0 / full scale and quantisation are accounted for:
        a bisection on the noise scale over a fixed Monte-Carlo draw of the decoding pixels.
        """
        cfg = self.cfg
        s = self._decoding_pixels(self.linear_frame(0, transmit="data"))
        if s.size == 0:
            raise SimError("the decoding columns or lit rows lie outside the stored frame: cannot set the SNR")
        sigma2 = float(np.mean(s**2)) / 10 ** (snr_db / 10)
        read = (1.0 - cfg.shot_fraction) * sigma2
        shot = cfg.shot_fraction * sigma2 / float(np.mean(s))
        z = np.random.default_rng([cfg.seed, 3]).standard_normal((4,) + s.shape)
        full = 1.0 if cfg.float_frames else float((1 << cfg.bit_depth) - 1)

        def mse(scale: float) -> float:
            lin = (s + np.sqrt(scale * (read + shot * s)) * z).astype(np.float32)
            back = decode_gamma(self._quantise(encode_gamma(lin, cfg.gamma)) / full, cfg.gamma)
            return float(np.mean((back - s) ** 2))

        lo, hi = 1e-6, 1.0
        while mse(hi) < sigma2:
            hi *= 2.0
            if hi > 1e3:
                raise SimError(f"SNR {cfg.snr_db} dB cannot be reached: clipping at black and at full "
                               f"scale limits how much noise a frame can show")
        for _ in range(40):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if mse(mid) < sigma2 else (lo, mid)
        self.noise_scale = math.sqrt(lo * hi)
        self.read_var = self.noise_scale * read
        self.shot_k = self.noise_scale * shot
        self.sigma2 = sigma2

    # -- timing ------------------------------------------------------------
    def frame_start_us(self, k: int) -> float:
        return k * 1e6 / self.cfg.fps

    def row0_start_us(self, k: int) -> float:
        """Start of stored row 0's exposure window in frame ``k``."""
        return self.frame_start_us(k) + self.cfg.crop_y * self.ts

    # -- light -------------------------------------------------------------
    def row_light(self, k: int, transmit: str | None = None) -> np.ndarray:
        """LED light (0 dark .. 1 on) integrated over each stored row's exposure in frame ``k``."""
        mode = self.cfg.transmit if transmit is None else transmit
        h = self.cfg.out_height
        if mode == "on":
            return np.ones(h)
        if mode == "off":
            return np.zeros(h)
        tau0 = self.row0_start_us(k)
        c = self.chip_us
        exp = self.cfg.link.exposure_us
        j0 = math.floor((tau0 - self.t0_us) / c) - 1
        n = math.ceil(((h - 1) * self.ts + exp) / c) + 3
        idx = (j0 + np.arange(n)) % self.stream.size
        start = self.t0_us + j0 * c - tau0
        lv = exposure.integrate_rows(self.stream[idx], start, c, np.arange(h) * self.ts, exp)
        ext = self.cfg.extinction
        return ext + (1.0 - ext) * lv

    def linear_frame(self, k: int, transmit: str | None = None) -> np.ndarray:
        """Noiseless linear light of the signal plane, stored-frame size (H x W float64)."""
        rows = self.row_profile * self.row_light(k, transmit)
        return np.multiply.outer(rows, self.col_profile) + self.cfg.background

    def _decoding_pixels(self, linear: np.ndarray) -> np.ndarray:
        a, b = self.lit_rows
        c0, c1 = self.decoding_cols
        return linear[a:b, c0:c1]

    def decoding_region(self) -> tuple[slice, slice]:
        """(rows, columns) of the stored frame over which the SNR is defined."""
        return slice(*self.lit_rows), slice(*self.decoding_cols)

    def noise_variance(self, linear: np.ndarray) -> np.ndarray:
        return self.read_var + self.shot_k * linear

    # -- camera ------------------------------------------------------------
    def _quantise(self, pix: np.ndarray) -> np.ndarray:
        if self.cfg.float_frames:
            return pix.astype(np.float32)
        full = (1 << self.cfg.bit_depth) - 1
        return np.rint(pix * full).astype(self.cfg.dtype)

    def _camera(self, linear: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noise in the linear domain, gamma, quantisation: pixel by pixel."""
        lin = linear.astype(np.float32)
        if self.cfg.snr_db is not None:
            sd = np.sqrt(self.read_var + self.shot_k * lin)
            lin += rng.standard_normal(lin.shape, dtype=np.float32) * sd
        return self._quantise(encode_gamma(lin, self.cfg.gamma))

    def _flat_lut(self, level: float) -> np.ndarray:
        """Camera output of a flat linear ``level`` at 65,536 equiprobable noise quantiles."""
        key = round(float(level), 12)
        lut = self._luts.get(key)
        if lut is None:
            if self.cfg.snr_db is None:
                z = np.zeros(_N_QUANTILES)
            else:
                z = _normal_quantiles() * math.sqrt(self.read_var + self.shot_k * level)
            lut = self._quantise(encode_gamma((level + z).astype(np.float32), self.cfg.gamma))
            self._luts[key] = lut
        return lut

    def _camera_plane(self, rows: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
        """One plane: the flat background everywhere (by table look-up of noise quantiles, which
        has the same distribution as the direct path), the source's rectangle computed directly."""
        cfg = self.cfg
        h, w = cfg.out_height, cfg.out_width
        bg = cfg.background * scale
        lut = self._flat_lut(bg)
        if cfg.snr_db is None:
            out = np.full((h, w), lut[0], dtype=lut.dtype)
        else:
            out = lut[rng.integers(0, _N_QUANTILES, size=(h, w), dtype=np.uint16)]
        (r0, r1), (q0, q1) = self._box
        if r1 > r0 and q1 > q0:
            lin = np.multiply.outer(rows[r0:r1] * scale, self.col_profile[q0:q1]) + bg
            out[r0:r1, q0:q1] = self._camera(lin, rng)
        return out

    def render(self, k: int) -> Frame:
        """Frame ``k`` as the camera would deliver it."""
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, 2, k])
        rows = self.row_profile * self.row_light(k)
        if cfg.channel == "gray":
            img = self._camera_plane(rows, 1.0, rng)
        else:
            planes = [self._camera_plane(rows, 1.0 if p == _PLANE[cfg.channel] else cfg.other_planes, rng)
                      for p in range(3)]
            img = cv2.merge(planes)  # H x W x 3 in RGB order; 3x faster than filling strided planes
        return Frame(image=img, index=k, timestamp_ns=int(round(k * 1e9 / cfg.fps)),
                     exposure_us=cfg.declared_exposure, source=f"occ-sim frame {k}")

    # -- truth -------------------------------------------------------------
    def truth_packets(self, k: int) -> list[dict]:
        """Packets wholly inside frame ``k``'s lit rows (docs/spec.md section 2 truth entries)."""
        if self.cfg.transmit != "data":
            return []
        a, b = self.lit_rows
        if b <= a:
            return []
        tau0 = self.row0_start_us(k)
        pkt_us = self.packet_chips * self.chip_us
        pkt_rows = pkt_us / self.ts
        p_first = math.ceil((tau0 + a * self.ts - self.t0_us) / pkt_us - 1e-9)
        out = []
        p = p_first
        while True:
            row = (self.t0_us + p * pkt_us - tau0) / self.ts
            if row + pkt_rows > b + 1e-9:
                break
            if row >= a - 1e-9:
                bits = self.payloads[p % len(self.payloads)]
                out.append({"frame": k, "row": round(row, 4), "data_bits": bits_to_str(bits),
                            "data_hex": bits_to_hex(bits), "packet": int(p % len(self.payloads))})
            p += 1
        return out

    def truth(self, n_frames: int, packets: list[dict] | None = None) -> dict:
        cfg = self.cfg
        if packets is None:
            packets = [t for k in range(n_frames) for t in self.truth_packets(k)]
        return {
            "framing": cfg.framing.to_dict(),
            "packets": packets,
            "frames": n_frames,
            "transmit": cfg.transmit,
            "payloads": [bits_to_str(p) for p in self.payloads],
            "true_exposure_us": cfg.link.exposure_us,
            "declared_exposure_us": cfg.declared_exposure,
            "chip_us": self.chip_us,
            "snr_db": cfg.snr_db,
            "lit_rows": list(self.lit_rows),
            "decoding_columns": list(self.decoding_cols),
            "row_convention": "row = (start of the header's first chip - start of stored row 0's exposure) / Ts",
            "sim": cfg.to_dict(),
        }


def simulate_frames(cfg: SimConfig, n_frames: int) -> Iterator[tuple[Frame, list[dict]]]:
    """Frames ``0 .. n_frames-1`` in memory, each with its truth packet dicts."""
    sim = Simulator(cfg)
    for k in range(n_frames):
        yield sim.render(k), sim.truth_packets(k)


def write_capture(cfg: SimConfig, n_frames: int, out_dir: str | Path, fmt: str | None = None,
                  progress: bool = False) -> Path:
    """Write a capture directory: frames, ``capture.json`` and ``truth.json``.  Returns ``out_dir``.

    ``fmt`` is ``"png"`` (default) or ``"npy"``; float frames are always NPY.
    """
    out = Path(out_dir)
    if fmt is None:
        fmt = "npy" if cfg.float_frames else "png"
    if cfg.float_frames and fmt != "npy":
        raise SimError("float32 frames can only be stored as NPY (fmt='npy')")
    sim = Simulator(cfg)
    extra = {"simulated": True, "generator": "occ-sim", "true_exposure_us": cfg.link.exposure_us}
    packets: list[dict] = []
    t_start = time.monotonic()
    last = t_start
    with CaptureWriter(out, cfg.scene(), fmt=fmt, extra=extra) as writer:
        for k in range(n_frames):
            writer.write(sim.render(k))
            packets.extend(sim.truth_packets(k))
            now = time.monotonic()
            if progress and (now - last > 1.0 or k == n_frames - 1) and n_frames > 1:
                last = now
                rate = (k + 1) / max(now - t_start, 1e-9)
                print(f"\rocc-sim: frame {k + 1}/{n_frames} ({rate:.1f} frames/s)", end="",
                      file=sys.stderr, flush=True)
    if progress and n_frames > 1:
        print(file=sys.stderr)
    write_truth(out, sim.truth(n_frames, packets))
    return out


# --------------------------------------------------------------------------- raw and ISP-processed captures
RAW_BLACK_LEVEL = 64  # IMX219, 10-bit units (SensorBlackLevels 4096 on libcamera's 16-bit scale)
ISP_MODES = ("clean", "default", "denoise", "sharpen", "curve")


def _bayer_sim(cfg: SimConfig, fmt) -> Simulator:
    """The scene as the sensor records it: linear, quantised to the raw format's bits."""
    return Simulator(replace(cfg, gamma=1.0, bit_depth=min(fmt.bits, 16) if fmt.bits > 8 else 8,
                             float_frames=False, channel="green" if cfg.channel == "gray" else cfg.channel))


def render_raw(sim: Simulator, k: int, fmt, black_level: int) -> np.ndarray:
    """Frame ``k`` as the sensor's packed raw buffer (rows, stride bytes): a Bayer mosaic of the
    three planes (the signal's plane at the green sites for a green or gray source), offset by
    the black level, packed as ``fmt`` (:mod:`receiver.io.raw`)."""
    from receiver.io import raw

    cfg = sim.cfg
    rng = np.random.default_rng([cfg.seed, 2, k])
    rows = sim.row_profile * sim.row_light(k)
    full = (1 << fmt.bits) - 1
    planes = {}
    for name, p in _PLANE.items():
        v = sim._camera_plane(rows, 1.0 if p == _PLANE[cfg.channel] else cfg.other_planes, rng)
        planes[name] = (black_level + np.rint(v.astype(np.float64) * ((full - black_level) / full))).astype(np.uint16)
    return raw.pack(raw.mosaic(planes, fmt), fmt)


def write_raw_capture(cfg: SimConfig, n_frames: int, out_dir: str | Path, raw_format: str = "SRGGB10_CSI2P",
                      black_level: int = RAW_BLACK_LEVEL) -> Path:
    """A capture of raw sensor frames: NPY files of the packed rows, ``raw_format`` in capture.json.

    ``width``/``height`` in capture.json are the sensor pixels of each raw frame; the receiver
    decodes their green sites (``width / 2`` columns a row, docs/pi.md)."""
    from receiver.io import raw

    fmt = raw.parse_format(raw_format)
    if cfg.float_frames:
        raise SimError("raw frames are integers: drop --float")
    if not 0 <= black_level < fmt.full_scale:
        raise SimError(f"black level {black_level} does not fit {fmt.name}")
    if cfg.out_width % 4 or cfg.out_height % 2 or cfg.crop_x % 2 or cfg.crop_y % 2:
        raise SimError("a raw frame needs an even crop origin, a width that is a multiple of 4 and an even height")
    sim = _bayer_sim(cfg, fmt)
    out = Path(out_dir)
    scene = replace(cfg.scene(), gamma=1.0, bit_depth=fmt.bits, black_level=float(black_level), channel="green")
    extra = {"simulated": True, "generator": "occ-sim", "true_exposure_us": cfg.link.exposure_us}
    packets: list[dict] = []
    with CaptureWriter(out, scene, fmt="npy", extra=extra, raw_format=fmt.name) as writer:
        for k in range(n_frames):
            ts = int(round(k * 1e9 / cfg.fps))
            writer.write(Frame(image=render_raw(sim, k, fmt, black_level), index=k, timestamp_ns=ts))
            packets.extend(sim.truth_packets(k))
    truth = sim.truth(n_frames, packets)
    truth["sim"]["raw_format"] = fmt.name
    write_truth(out, truth)
    return out


def render_isp(sim: Simulator, k: int, variant: str = "default") -> np.ndarray:
    """Frame ``k``'s signal plane through the ISP settings ``variant`` (:func:`receiver.io.isp.process`),
    8-bit: ``default`` is the processed stream of a camera left at its defaults."""
    from receiver.io import isp

    cfg = sim.cfg
    rng = np.random.default_rng([cfg.seed, 2, k])
    rows = sim.row_profile * sim.row_light(k)
    linear = sim._camera_plane(rows, 1.0, rng)  # float32, noisy, linear (the simulator runs with float frames)
    a, b = sim.lit_rows
    level = float(np.mean(sim._decoding_pixels(sim.linear_frame(0)))) if b > a else cfg.background
    sd = math.sqrt(max(sim.read_var + sim.shot_k * level, 0.0))
    return np.rint(isp.process(linear, sd, variant) * 255).astype(np.uint8)


def receiver_isp_flags(variant: str) -> list[bool]:
    from receiver.io import isp

    return list(isp.VARIANTS[variant])


def write_isp_capture(cfg: SimConfig, n_frames: int, out_dir: str | Path, variant: str = "default") -> Path:
    """A capture of the processed stream of a Pi camera at its ISP defaults: denoise, adaptive
    contrast, the default tone curve and sharpening, decoded as sRGB (what the receiver assumed
    before it set the ISP itself).  Gray 8-bit PNG frames."""
    sim = Simulator(replace(cfg, gamma=1.0, float_frames=True, channel="gray"))
    scene = replace(cfg.scene(), gamma="srgb", bit_depth=8, channel="gray")
    extra = {"simulated": True, "generator": "occ-sim", "true_exposure_us": cfg.link.exposure_us,
             "isp": f"{variant} (simulated, receiver.io.isp.VARIANTS: denoise, adaptive contrast, Pi tone "
                    f"curve, sharpening = {receiver_isp_flags(variant)})"}
    packets: list[dict] = []
    with CaptureWriter(Path(out_dir), scene, fmt="png", extra=extra) as writer:
        for k in range(n_frames):
            writer.write(Frame(image=render_isp(sim, k, variant), index=k, timestamp_ns=int(round(k * 1e9 / cfg.fps))))
            packets.extend(sim.truth_packets(k))
    write_truth(out_dir, sim.truth(n_frames, packets))
    return Path(out_dir)


# --------------------------------------------------------------------------- command line
def _gamma_arg(text: str) -> str | float:
    try:
        return parse_gamma(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _snr_arg(text: str) -> float | None:
    if text.lower() in ("none", "inf", "off"):
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"SNR must be a number of dB or 'none', got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    d = SimConfig()
    lk = d.link
    p = argparse.ArgumentParser(
        prog="occ-sim",
        description="Simulate a rolling-shutter OCC capture: writes OUT_DIR/capture.json, the frames\n"
                    "and truth.json (docs/spec.md section 2). Defaults are the paper's link: Ts 18.904 us,\n"
                    "exposure 444 us, chip 94.5 us (ESR 4.70), 1920x1080 at 30 fps; packets 11111 +\n"
                    "42 stuffed data bits + 0, cycled back to back; the SNR is camera-domain\n"
                    "(docs/spec.md section 1), measured on the 16 columns at the source's centre.",
        epilog="examples:\n"
               "  occ-sim captured/                       10 full frames, 20 dB, 8-bit sRGB PNG\n"
               "  occ-sim small/ -n 4 --keep-columns 64   small fast test capture\n"
               "  occ-sim idle/ --transmit on             LED steady on: nothing transmitted\n"
               "  occ-sim hard/ --exposure-us 661.5 --snr-db 5 --bit-depth 16 --declared-exposure-us 650\n"
               "  occ-sim cm3/ --camera-model imx708-1080p --keep-columns 64   Camera Module 3 timing",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", metavar="OUT_DIR", help="capture directory to write (created if needed)")
    p.add_argument("-n", "--frames", type=int, default=10, help="number of frames (default 10)")
    p.add_argument("--force", action="store_true", help="overwrite a capture already in OUT_DIR")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary on stderr")
    g = p.add_argument_group("link")
    g.add_argument("--row-period-us", type=float, default=None,
                   help=f"row period Ts (default: the camera model's, else {lk.row_period_us})")
    g.add_argument("--camera-model", default=None, metavar="NAME",
                   help="camera table entry (receiver/phy/sensors.py): its row period, sensor size (unless "
                        "--width/--height), exposure step (the true exposure is the requested one rounded to "
                        "it) and, if the readout needs it, a lower frame rate (unless --fps)")
    g.add_argument("--exposure-us", type=float, default=lk.exposure_us, help="true exposure (default %(default)s)")
    g.add_argument("--declared-exposure-us", type=float, default=None,
                   help="exposure written to capture.json (default: the true one)")
    g.add_argument("--symbol-us", type=float, default=lk.symbol_us, help="chip time (default %(default)s)")
    g.add_argument("--fps", type=float, default=None, help=f"frame rate (default {d.fps:g})")
    g.add_argument("--ppm", type=float, default=0.0, help="transmitter clock offset in ppm (default 0)")
    g = p.add_argument_group("transmitter")
    g.add_argument("--transmit", choices=TRANSMIT_MODES, default="data",
                   help="'data' (default), or nothing transmitted: LED steady 'on' or 'off'")
    g.add_argument("--payload", action="append", metavar="BITS", default=None,
                   help="data bits of a packet to cycle (repeatable; default: random payloads)")
    g.add_argument("--packets", type=int, default=d.n_random_packets,
                   help="number of random payloads in the cycle (default %(default)s)")
    g.add_argument("--header", default=d.framing.header, help="header bits (default %(default)s)")
    g.add_argument("--data-bits", type=int, default=d.framing.data_bits, help="data bits (default %(default)s)")
    g.add_argument("--stuff-every", type=int, default=d.framing.stuff_every,
                   help="one stuffed bit after every N data bits (default %(default)s)")
    g.add_argument("--trailer", default=d.framing.trailer, help="trailer bits (default %(default)s)")
    g.add_argument("--waveform", metavar="FILE", default=None,
                   help="transmit this waveform instead (occ-tx's CSV of time_us,level, or its WAV), "
                        "cycled; with --ppm and --jitter-us")
    g.add_argument("--jitter-us", type=float, default=0.0,
                   help="RMS jitter of every --waveform edge in microseconds (default 0)")
    g = p.add_argument_group("scene")
    g.add_argument("--width", type=int, default=None, help=f"sensor width (default {d.width}, or the camera model's)")
    g.add_argument("--height", type=int, default=None,
                   help=f"sensor height (default {d.height}, or the camera model's)")
    g.add_argument("--source-rows", type=float, nargs=2, metavar=("TOP", "BOTTOM"), default=d.source_rows,
                   help="lit rows as fractions of the height (default %(default)s)")
    g.add_argument("--source-x", type=float, default=d.source_x,
                   help="centre of the source as a fraction of the width (default %(default)s)")
    g.add_argument("--source-width", type=int, default=d.source_width,
                   help="width of the lit column band in pixels (default %(default)s)")
    g.add_argument("--falloff-v", type=float, default=d.falloff_v,
                   help="relative loss of light at the top/bottom of the source (default %(default)s)")
    g.add_argument("--falloff-h", type=float, default=d.falloff_h,
                   help="relative loss of light at the left/right of the source (default %(default)s)")
    g.add_argument("--peak", type=float, default=d.peak, help="linear level of the LED on (default %(default)s)")
    g.add_argument("--background", type=float, default=d.background,
                   help="linear background level (default %(default)s)")
    g.add_argument("--extinction", type=float, default=d.extinction,
                   help="LED off level relative to on (default %(default)s)")
    g = p.add_argument_group("camera")
    g.add_argument("--snr-db", type=_snr_arg, default=d.snr_db,
                   help="camera-domain SNR in dB (docs/spec.md section 1), or 'none' (default %(default)s)")
    g.add_argument("--shot-fraction", type=float, default=d.shot_fraction,
                   help="share of the noise variance that is shot noise (default %(default)s)")
    g.add_argument("--gamma", type=_gamma_arg, default=d.gamma, help="'srgb', 'linear' or a power g (default srgb)")
    g.add_argument("--bit-depth", type=int, choices=(8, 10, 12, 16), default=d.bit_depth,
                   help="quantisation (default %(default)s)")
    g.add_argument("--float", dest="float_frames", action="store_true", help="float32 NPY frames instead")
    g.add_argument("--format", choices=("png", "npy"), default=None, help="frame files (default png)")
    g.add_argument("--channel", choices=CHANNELS, default=d.channel,
                   help="colour plane carrying the signal, or gray frames (default %(default)s)")
    g.add_argument("--raw-format", default=None, metavar="FMT",
                   help="write raw sensor frames in this packed format instead (e.g. SRGGB10_CSI2P, "
                        "SRGGB12_CSI2P; NPY of the packed rows, docs/pi.md)")
    g.add_argument("--black-level", type=int, default=RAW_BLACK_LEVEL,
                   help="black level of raw frames, in the raw format's units (default %(default)s)")
    g.add_argument("--isp", choices=ISP_MODES, default="clean",
                   help="processed frames: 'clean' (sRGB tone curve, no filters: the receiver's ISP "
                        "settings, default), 'default' (a model of a Pi ISP left at its defaults), or the clean "
                        "settings with one default left on: 'denoise', 'sharpen', 'curve' (docs/pi.md)")
    g = p.add_argument_group("cropping")
    g.add_argument("--keep-columns", type=int, default=None, metavar="N",
                   help="store only N columns centred on the source (e.g. 64)")
    g.add_argument("--crop-x", type=int, default=0, help="first sensor column stored (default 0)")
    g.add_argument("--crop-y", type=int, default=0, help="first sensor row stored; shifts row timing (default 0)")
    g.add_argument("--crop-width", type=int, default=None, help="columns stored (default: to the edge)")
    g.add_argument("--crop-height", type=int, default=None, help="rows stored (default: to the edge)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    return p


def _camera_defaults(a: argparse.Namespace) -> dict:
    """Row period, sensor size, frame rate and true exposure: the options given, else the camera
    model's (``--camera-model``), else the paper's defaults."""
    from receiver.phy.sensors import lookup

    d = SimConfig()
    out = {"row_period_us": a.row_period_us, "width": a.width, "height": a.height, "fps": a.fps,
           "exposure_us": a.exposure_us, "camera_model": None}
    if a.camera_model:
        mode = lookup(a.camera_model)  # SensorError (a ValueError) lists the known names
        out["camera_model"] = mode.name
        out["exposure_us"] = mode.quantize_exposure(a.exposure_us)
        for k, v in (("row_period_us", mode.row_period_us), ("width", mode.width), ("height", mode.height)):
            if out[k] is None:
                out[k] = v
    for k, v in (("row_period_us", d.link.row_period_us), ("width", d.width), ("height", d.height)):
        if out[k] is None:
            out[k] = v
    if out["fps"] is None:
        readout_s = out["height"] * out["row_period_us"] * 1e-6
        out["fps"] = d.fps if readout_s * d.fps <= 1 or not a.camera_model else math.floor(10 / readout_s) / 10
    return out


def config_from_args(a: argparse.Namespace) -> SimConfig:
    c = _camera_defaults(a)
    cfg = SimConfig(
        link=LinkParams(c["row_period_us"], c["exposure_us"], a.symbol_us),
        framing=Framing(header=a.header, data_bits=a.data_bits, stuff_every=a.stuff_every, trailer=a.trailer),
        width=c["width"], height=c["height"], fps=c["fps"], camera_model=c["camera_model"], snr_db=a.snr_db, shot_fraction=a.shot_fraction,
        gamma=a.gamma, bit_depth=a.bit_depth, float_frames=a.float_frames, channel=a.channel,
        source_rows=tuple(a.source_rows), source_x=a.source_x, source_width=a.source_width,
        falloff_v=a.falloff_v, falloff_h=a.falloff_h, peak=a.peak, background=a.background,
        extinction=a.extinction, declared_exposure_us=a.declared_exposure_us, transmit=a.transmit,
        payloads=tuple(a.payload) if a.payload else None, n_random_packets=a.packets, tx_ppm=a.ppm,
        crop_x=a.crop_x, crop_y=a.crop_y, crop_width=a.crop_width, crop_height=a.crop_height, seed=a.seed)
    if a.keep_columns is not None:
        cfg = cfg.keep_columns(a.keep_columns)
    return cfg


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    if a.frames < 1:
        parser.error("--frames must be at least 1")
    try:
        cfg = config_from_args(a)
    except (ValueError, TypeError) as e:  # SimError, LinkError, FramingError
        parser.error(str(e))
    out = Path(a.out_dir)
    if out.exists() and not out.is_dir():
        parser.error(f"{out} exists and is not a directory")
    old = [p for p in out.glob("*") if p.name in ("capture.json", "truth.json") or
           (p.name.startswith("frame_") and p.suffix in (".png", ".npy"))] if out.is_dir() else []
    if old and not a.force:
        parser.error(f"{out} already holds a capture; pass --force to overwrite it")
    for p in old:
        p.unlink()
    t0 = time.monotonic()
    try:
        if a.waveform is not None:
            _write_from_waveform(a, cfg, out)
        elif a.raw_format:
            write_raw_capture(cfg, a.frames, out, a.raw_format, a.black_level)
        elif a.isp != "clean":
            write_isp_capture(cfg, a.frames, out, a.isp)
        else:
            write_capture(cfg, a.frames, out, fmt=a.format, progress=not a.quiet)
    except (SimError, ValueError) as e:  # WaveformError and RawFormatError are ValueErrors
        parser.error(str(e))
    dt = time.monotonic() - t0
    if not a.quiet:
        import json

        n_pk = len(json.loads((out / "truth.json").read_text())["packets"])
        kind = "float32" if cfg.float_frames else f"{cfg.bit_depth}-bit"
        snr = "noiseless" if cfg.snr_db is None else f"SNR {cfg.snr_db:g} dB"
        print(f"occ-sim: wrote {a.frames} frames {cfg.out_width}x{cfg.out_height} ({kind} {cfg.gamma} "
              f"{cfg.channel}) to {out}: exposure {cfg.link.exposure_us:g} us (declared "
              f"{cfg.declared_exposure:g}), ESR {cfg.link.esr:.2f}, {snr}, transmit={cfg.transmit}, "
              f"{n_pk} truth packets, {dt:.1f} s", file=sys.stderr)
    return 0



# --------------------------------------------------------------------------- any transmitted waveform
class WaveformSimulator(Simulator):
    """The same scene and camera, lit by an arbitrary transmitted waveform
    (:class:`receiver.tx.waveform.Waveform`: occ-tx's output, or a file of levels against time)
    instead of the configured packet cycle.

    The waveform's cycle repeats from ``t0_us``; the transmitter's clock runs ``cfg.tx_ppm`` fast
    (every time of the waveform divided by ``1 + ppm``), and every edge of every cycle moves by
    Gaussian ``jitter_us`` RMS.  Rows integrate it through :func:`receiver.phy.exposure.running_integral`
    (the one exposure model): ``(I(t + t_exp) - I(t)) / t_exp``.
    """

    def __init__(self, cfg: SimConfig, wave, jitter_us: float = 0.0):
        self.wave = wave
        self.jitter_us = float(jitter_us)
        if not (math.isfinite(self.jitter_us) and self.jitter_us >= 0):
            raise SimError(f"jitter_us must be a non-negative number, got {jitter_us}")
        if cfg.transmit != "data":
            raise SimError("a waveform is a transmission: transmit must be 'data'")
        self._scale = 1.0 / (1.0 + cfg.tx_ppm * 1e-6)
        self.period_us = wave.period_us * self._scale
        rng = np.random.default_rng([cfg.seed, 5])
        self.w_t0_us = -(rng.uniform(0.0, self.period_us) if cfg.tx_phase_us is None else float(cfg.tx_phase_us))
        super().__init__(cfg)  # the scene, the camera and its noise (calibrated on this waveform's frame 0)

    def _edges(self, c0: int, c1: int) -> tuple[np.ndarray, np.ndarray]:
        """Edges (us, scene time) and levels of cycles c0 .. c1-1, jittered per cycle."""
        from receiver.tx.waveform import jittered_edges

        base = (self.wave.edges_us - self.wave.edges_us[0]) * self._scale
        es, ls = [], []
        for c in range(c0, c1):
            e = base
            if self.jitter_us > 0:
                e = jittered_edges(base, self.jitter_us, np.random.default_rng([self.cfg.seed, 6, c % (1 << 62)]))
            es.append(self.w_t0_us + c * self.period_us + e[:-1])
            ls.append(self.wave.levels)
        es.append(np.array([self.w_t0_us + c1 * self.period_us]))
        return np.concatenate(es), np.concatenate(ls)

    def row_light(self, k: int, transmit: str | None = None) -> np.ndarray:
        mode = "data" if transmit is None else transmit
        if mode != "data":
            return super().row_light(k, mode)
        h = self.cfg.out_height
        tau0 = self.row0_start_us(k)
        exp = self.cfg.link.exposure_us
        starts = tau0 + np.arange(h) * self.ts
        c0 = math.floor((starts[0] - self.w_t0_us) / self.period_us)
        c1 = math.floor((starts[-1] + exp - self.w_t0_us) / self.period_us) + 1
        edges, levels = self._edges(c0, c1)
        lv = (exposure.running_integral(levels, edges, starts + exp) -
              exposure.running_integral(levels, edges, starts)) / exp
        ext = self.cfg.extinction
        return ext + (1.0 - ext) * lv

    def truth_packets(self, k: int) -> list[dict]:
        wave = self.wave
        if not wave.packets or not wave.packet_us:
            return []
        a, b = self.lit_rows
        tau0 = self.row0_start_us(k)
        pkt_rows = wave.packet_us * self._scale / self.ts
        lo_t, hi_t = tau0 + a * self.ts, tau0 + b * self.ts
        c0 = math.floor((lo_t - self.w_t0_us) / self.period_us) - 1
        c1 = math.floor((hi_t - self.w_t0_us) / self.period_us) + 1
        out = []
        base0 = self.wave.edges_us[0]
        for c in range(c0, c1 + 1):
            for i, (start, bits) in enumerate(wave.packets):
                t = self.w_t0_us + c * self.period_us + (start - base0) * self._scale
                row = (t - tau0) / self.ts
                if row >= a - 1e-9 and row + pkt_rows <= b + 1e-9:
                    out.append({"frame": k, "row": round(row, 4), "data_bits": bits,
                                "data_hex": bits_to_hex(np.frombuffer(bits.encode(), np.uint8) - ord("0")),
                                "packet": i})
        out.sort(key=lambda d: d["row"])
        return out

    def truth(self, n_frames: int, packets: list[dict] | None = None) -> dict:
        t = super().truth(n_frames, packets)
        t["payloads"] = [bits for _, bits in self.wave.packets]
        t["waveform"] = {"period_us": self.wave.period_us, "edges": int(self.wave.edges_us.size),
                         "tx_ppm": self.cfg.tx_ppm, "jitter_us": self.jitter_us}
        return t


def load_waveform(path: str | Path):
    """A waveform file for ``occ-sim --waveform``: occ-tx's CSV (``time_us,level``) or WAV.  When an
    ``occ_tx.json`` lies beside it, its packets become the truth."""
    import json

    from receiver.tx.waveform import Waveform

    p = Path(path)
    if p.suffix.lower() == ".wav":
        from receiver.tx.targets import read_wav

        wave = read_wav(p)
    else:
        wave = Waveform.read_csv(p)
    meta = p.with_name("occ_tx.json")
    if meta.is_file():
        m = json.loads(meta.read_text())
        chip = float(m["plan"]["actual_chip_us"])
        fr = Framing.from_dict(m["framing"])
        wave = Waveform(wave.edges_us, wave.levels,
                        tuple((wave.edges_us[0] + s * chip, b) for s, b in zip(m["packet_starts_chip"], m["packets"])),
                        fr.chips * chip)
    return wave


def simulate_waveform_frames(cfg: SimConfig, wave, n_frames: int, jitter_us: float = 0.0
                             ) -> Iterator[tuple[Frame, list[dict]]]:
    """Frames ``0 .. n_frames-1`` of a scene lit by ``wave``, each with its truth packet dicts."""
    sim = WaveformSimulator(cfg, wave, jitter_us)
    for k in range(n_frames):
        yield sim.render(k), sim.truth_packets(k)


def write_waveform_capture(cfg: SimConfig, wave, n_frames: int, out_dir: str | Path, jitter_us: float = 0.0,
                           fmt: str | None = None) -> Path:
    """:func:`write_capture` for a scene lit by ``wave``."""
    out = Path(out_dir)
    fmt = fmt or ("npy" if cfg.float_frames else "png")
    sim = WaveformSimulator(cfg, wave, jitter_us)
    extra = {"simulated": True, "generator": "occ-sim --waveform", "true_exposure_us": cfg.link.exposure_us}
    packets: list[dict] = []
    with CaptureWriter(out, cfg.scene(), fmt=fmt, extra=extra) as writer:
        for k in range(n_frames):
            writer.write(sim.render(k))
            packets.extend(sim.truth_packets(k))
    write_truth(out, sim.truth(n_frames, packets))
    return out


def _write_from_waveform(a: argparse.Namespace, cfg: SimConfig, out: Path) -> None:
    """``occ-sim --waveform FILE``: the scene lit by a waveform file; framing from occ_tx.json beside it."""
    import json

    wave = load_waveform(a.waveform)
    meta = Path(a.waveform).with_name("occ_tx.json")
    if meta.is_file():
        cfg = replace(cfg, framing=Framing.from_dict(json.loads(meta.read_text())["framing"]))
    write_waveform_capture(cfg, wave, a.frames, out, jitter_us=a.jitter_us, fmt=a.format)


if __name__ == "__main__":
    sys.exit(main())
