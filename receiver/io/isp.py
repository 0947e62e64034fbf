"""What a Raspberry Pi ISP does to the processed stream, and the tone curve the receiver sets.

The receiver decodes linear light.  The Pi's ISP turns the sensor's linear Bayer data into
the processed ``main`` stream through, among others (libcamera's Raspberry Pi IPA, the
sensor's tuning file):

* spatial denoise (``rpi.sdn``): a bilateral-like filter over neighbouring pixels, rows included;
* the tone curve (``rpi.contrast``'s ``gamma_curve``) with adaptive contrast enhancement
  (``ce_enable``): a per-frame stretch of the histogram's ends;
* sharpening (``rpi.sharpen``): an unsharp mask on the encoded image, rows included.

A rolling-shutter link's signal runs down the rows, so denoise and sharpening filter the very
waveform the equalizer must undo, and the default curve is not sRGB.  The backend switches
them off (``Sharpness`` 0, ``NoiseReductionMode`` off, ``ce_enable`` 0) and installs an sRGB
tone curve (:func:`srgb_tone_curve`), which the receiver inverts exactly.

:func:`default_isp` is a model of the default processing, for the simulator
(``occ-sim --isp default``), so that what each setting does to the bit error rate can be
measured (docs/pi.md).  It is a model: the filter sizes and strengths are the tuning files'
defaults as documented, not a bit-exact copy of the hardware.
"""

from __future__ import annotations

import cv2
import numpy as np

from receiver.phy.gamma import encode_gamma

# The IMX219 tuning file's default tone curve (libcamera, src/ipa/rpi/vc4/data/imx219.json,
# rpi.contrast gamma_curve), sampled at a few inputs: (linear in, encoded out) on 0..1.
PI_DEFAULT_TONE_CURVE = np.array([
    (0.0, 0.0), (1 / 64, 0.0769), (1 / 32, 0.1425), (1 / 16, 0.2336), (1 / 8, 0.3928),
    (1 / 4, 0.6202), (1 / 2, 0.8374), (3 / 4, 0.9336), (1.0, 1.0),
])
SDN_DEVIATION = 3.2  # rpi.sdn: pixels within this many noise deviations are averaged
SDN_STRENGTH = 0.75  # rpi.sdn: share of the filtered value in the output
SHARPEN_STRENGTH = 1.0  # rpi.sharpen / the Sharpness control's default
SHARPEN_SIGMA = 1.0  # pixels
ACE_LO_MAX, ACE_HI_MAX = 500 / 65535, 2000 / 65535  # rpi.contrast lo_max / hi_max: most the ends move


def srgb_tone_curve(points: int = 48) -> list[int]:
    """libcamera's ``gamma_curve`` (x0, y0, x1, y1, ... on 0..65535) for the sRGB transfer function,
    denser near black where the curve bends most."""
    x = np.unique(np.round(65535 * np.linspace(0.0, 1.0, points) ** 2.5).astype(int))
    y = np.round(65535 * encode_gamma(x / 65535.0, "srgb")).astype(int)
    return [int(v) for pair in zip(x, y) for v in pair]


def pi_default_curve(linear: np.ndarray) -> np.ndarray:
    """The default tone curve (piecewise linear through :data:`PI_DEFAULT_TONE_CURVE`)."""
    return np.interp(linear, PI_DEFAULT_TONE_CURVE[:, 0], PI_DEFAULT_TONE_CURVE[:, 1])


def denoise(plane: np.ndarray, noise_sd: float) -> np.ndarray:
    """Spatial denoise of a linear float32 plane: a 5x5 bilateral filter whose range is
    ``SDN_DEVIATION`` noise deviations, blended in at ``SDN_STRENGTH``."""
    if noise_sd <= 0:
        return plane
    filtered = cv2.bilateralFilter(plane.astype(np.float32), 5, float(SDN_DEVIATION * noise_sd), 1.5)
    return (SDN_STRENGTH * filtered + (1 - SDN_STRENGTH) * plane).astype(np.float32)


def adaptive_contrast(plane: np.ndarray) -> np.ndarray:
    """The frame's 1st percentile pulled down and 99th pushed up by at most lo_max / hi_max."""
    lo, hi = np.percentile(plane[:: 4, :: 4], [1, 99])
    new_lo, new_hi = max(0.0, lo - ACE_LO_MAX), min(1.0, hi + ACE_HI_MAX)
    if hi - lo <= 1e-6:
        return plane
    return ((plane - lo) * ((new_hi - new_lo) / (hi - lo)) + new_lo).astype(np.float32)


def sharpen(encoded: np.ndarray) -> np.ndarray:
    """Unsharp mask of an encoded (0..1) plane, clipped."""
    blur = cv2.GaussianBlur(encoded.astype(np.float32), (0, 0), SHARPEN_SIGMA)
    return np.clip(encoded + SHARPEN_STRENGTH * (encoded - blur), 0.0, 1.0)


# what each simulated ISP setting switches on: (denoise, adaptive contrast, Pi default curve, sharpening)
VARIANTS = {
    "default": (True, True, True, True),  # the ISP as it comes
    "denoise": (True, False, False, False),  # the clean settings with spatial denoise left on
    "sharpen": (False, False, False, True),  # ... with sharpening left on
    "curve": (False, True, True, False),  # ... with the default tone curve and adaptive contrast
}


def process(linear: np.ndarray, noise_sd: float, variant: str = "default") -> np.ndarray:
    """A linear, noisy float plane (0..1) through the ISP settings ``variant`` (:data:`VARIANTS`): denoise,
    adaptive contrast, the default tone curve (else sRGB), sharpening.  Returns the encoded plane
    (0..1, float32), which the receiver decodes as sRGB."""
    dn, ace, pi_curve, sharp = VARIANTS[variant]
    x = np.clip(linear, 0.0, 1.0).astype(np.float32)
    if dn:
        x = denoise(x, noise_sd)
    if ace:
        x = adaptive_contrast(np.clip(x, 0.0, 1.0))
    x = np.clip(x, 0.0, 1.0)
    y = (pi_default_curve(x) if pi_curve else encode_gamma(x, "srgb")).astype(np.float32)
    return (sharpen(y) if sharp else y).astype(np.float32)


def default_isp(linear: np.ndarray, noise_sd: float) -> np.ndarray:
    """The default ISP: denoise, adaptive contrast, the default tone curve, sharpening."""
    return process(linear, noise_sd, "default")
