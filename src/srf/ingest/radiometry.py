"""From encoded pixel values to linear radiance.

A camera's file stores *encoded* values v in [0, 1] (code / 255 or code / 65535, see
:class:`srf.ingest.images.Image`); the renderer needs values proportional to radiance. The
encodings (curves from v to linear l):

- ``"linear"``: l = v. Raw-converted 16-bit TIFF/PNG, and every EXR (an EXR is linear).
- ``"srgb"``: the IEC 61966-2-1 piecewise curve, l = v / 12.92 for v <= 0.04045, else
  ((v + 0.055) / 1.055) ** 2.4; its inverse (:func:`linear_to_srgb`) is v = 12.92 l for
  l <= 0.0031308, else 1.055 l ** (1 / 2.4) - 0.055. JPEGs and most 8-bit PNGs.
- ``"gamma"``: a pure power law, l = v ** gamma (gamma in (0, 10], 2.2 by default).
- ``"response"``: a measured inverse camera response, an (N, 3) table of the linear value of each
  integer code (N = 256 for 8-bit images, 65536 for 16-bit), per RGB channel, e.g. from
  :func:`response_from_brackets`.

Then a black level b (a sensor's offset, in the linear domain, as a fraction of full scale) is
removed: l' = max(l - b, 0) / (1 - b), so b maps to 0 and full scale stays 1.

Brackets (the same view at several exposure times t) are merged by :func:`merge_brackets` into
one linear image in units of value per unit exposure time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from srf.errors import InputError
from srf.ingest.images import Image

__all__ = [
    "ENCODINGS",
    "MIN_WEIGHT",
    "SATURATION_LEVEL",
    "gamma_to_linear",
    "hat_weight",
    "linear_to_srgb",
    "linearize",
    "merge_brackets",
    "response_from_brackets",
    "saturated",
    "srgb_to_linear",
]

#: The encodings :func:`linearize` knows.
ENCODINGS = ("linear", "srgb", "gamma", "response")
#: Encoded value at or above which a channel counts as clipped (:func:`saturated`).
SATURATION_LEVEL = 0.98
#: The weight of an unsaturated value that the hat puts at 0 (codes 0 and 1.0), so that a pixel
#: dark in every bracket still gets an (exposure-weighted) mean rather than nothing.
MIN_WEIGHT = 1e-3

_SRGB_KNEE = 0.04045
_SRGB_LINEAR_KNEE = 0.0031308


def srgb_to_linear(v) -> np.ndarray:
    """sRGB-encoded values -> linear (IEC 61966-2-1), float32. Values below the knee, negative
    ones included, follow the linear segment; values above 1 follow the power segment."""
    v = np.asarray(v, np.float64)
    lin = np.where(v <= _SRGB_KNEE, v / 12.92, np.power((np.maximum(v, _SRGB_KNEE) + 0.055) / 1.055, 2.4))
    return lin.astype(np.float32)


def linear_to_srgb(v) -> np.ndarray:
    """Linear values -> sRGB-encoded (IEC 61966-2-1), float32; the inverse of
    :func:`srgb_to_linear`. Not clipped (values above 1 encode above 1)."""
    v = np.asarray(v, np.float64)
    enc = np.where(v <= _SRGB_LINEAR_KNEE, 12.92 * v,
                   1.055 * np.power(np.maximum(v, _SRGB_LINEAR_KNEE), 1 / 2.4) - 0.055)
    return enc.astype(np.float32)


def _check_gamma(gamma) -> float:
    try:
        g = float(gamma)
    except (TypeError, ValueError):
        raise InputError(f"gamma must be a number in (0, 10], got {gamma!r}") from None
    if not (0.0 < g <= 10.0):
        raise InputError(f"gamma must be in (0, 10], got {gamma!r}")
    return g


def gamma_to_linear(v, gamma: float) -> np.ndarray:
    """Power-law encoded values -> linear: max(v, 0) ** gamma, float32. gamma in (0, 10]."""
    g = _check_gamma(gamma)
    return np.power(np.maximum(np.asarray(v, np.float64), 0.0), g).astype(np.float32)


def _check_black(black_level) -> float:
    try:
        b = float(black_level)
    except (TypeError, ValueError):
        raise InputError(f"black level must be a number in [0, 1), got {black_level!r}") from None
    if not (0.0 <= b < 1.0):
        raise InputError(f"black level must be in [0, 1) (a fraction of full scale), got {black_level!r}")
    return b


def _check_image(img, what: str = "image") -> Image:
    if not isinstance(img, Image):
        raise InputError(f"{what} must be an srf.ingest.images.Image, got {type(img).__name__}")
    return img


def _check_response(response, img: Image) -> np.ndarray:
    if img.kind == "float":
        raise InputError("encoding 'response' needs an 8- or 16-bit image; this one is float (an EXR is linear)")
    n = 256 if img.kind == "uint8" else 65536
    r = np.asarray(response, np.float32)
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] != n:
        raise InputError(f"a response table for {img.kind} images is ({n}, 3): the linear value of each code "
                         f"per channel; got shape {r.shape}")
    if not np.isfinite(r).all() or float(r.min()) < 0:
        raise InputError("a response table holds finite, non-negative values")
    return r


def linearize(img: Image, encoding: str, gamma: float = 2.2, black_level: float = 0.0,
              response: np.ndarray | None = None) -> np.ndarray:
    """Encoded pixels -> linear (H, W, 3) float32 (see the module's docstring for the curves),
    then the black level removed: max(l - b, 0) / (1 - b).

    InputError (one line) for an unknown encoding, a float image (EXR) with an encoding other
    than "linear", a black level outside [0, 1), a gamma outside (0, 10], a "response" encoding
    without a table of the right shape (or a table given with another encoding)."""
    img = _check_image(img)
    if encoding not in ENCODINGS:
        raise InputError(f"unknown encoding {encoding!r}; expected one of {', '.join(ENCODINGS)}")
    b = _check_black(black_level)
    _check_gamma(gamma)
    if img.kind == "float" and encoding != "linear":
        raise InputError(f"encoding {encoding!r} does not apply to a float image: an EXR holds linear values "
                         "(use encoding 'linear')")
    if response is not None and encoding != "response":
        raise InputError(f"a response table was given with encoding {encoding!r}; it is used only by 'response'")
    v = img.pixels
    if encoding == "linear":
        lin = v.astype(np.float32, copy=True)
    elif encoding == "srgb":
        lin = srgb_to_linear(v)
    elif encoding == "gamma":
        lin = gamma_to_linear(v, gamma)
    else:
        if response is None:
            raise InputError("encoding 'response' needs a response table (the linear value of each code)")
        r = _check_response(response, img)
        codes = np.rint(v * (len(r) - 1)).astype(np.intp)
        lin = np.stack([r[codes[..., c], c] for c in range(3)], axis=-1)
    if b > 0.0:
        lin = (np.maximum(lin - np.float32(b), 0.0) / np.float32(1.0 - b)).astype(np.float32)
    return np.ascontiguousarray(lin, np.float32)


def _check_level(level) -> float:
    try:
        x = float(level)
    except (TypeError, ValueError):
        raise InputError(f"saturation level must be a number in (0, 1], got {level!r}") from None
    if not (0.0 < x <= 1.0):
        raise InputError(f"saturation level must be in (0, 1] (an encoded value), got {level!r}")
    return x


def saturated(img: Image, level: float = SATURATION_LEVEL) -> np.ndarray:
    """(H, W) bool: pixels with any channel's encoded value at or above ``level`` (clipped by
    the sensor or the encoder). A float image (EXR) has none."""
    img = _check_image(img)
    x = _check_level(level)
    if img.kind == "float":
        return np.zeros(img.pixels.shape[:2], bool)
    return (img.pixels >= np.float32(x)).any(axis=2)


def hat_weight(v: np.ndarray) -> np.ndarray:
    """The hat on encoded values in [0, 1] that :func:`merge_brackets` uses: 1 - |2 v - 1|
    (1 at mid-scale, falling linearly to 0 at black and at full scale), at least
    :data:`MIN_WEIGHT`; float32."""
    v = np.asarray(v, np.float32)
    return np.maximum(1.0 - np.abs(2.0 * v - 1.0), np.float32(MIN_WEIGHT)).astype(np.float32)


def _check_exposures(exposures, n: int) -> np.ndarray:
    try:
        t = np.asarray([float(e) for e in exposures], np.float64)
    except (TypeError, ValueError):
        raise InputError(f"exposures must be numbers (seconds), got {exposures!r}"[:200]) from None
    if len(t) != n:
        raise InputError(f"{n} images but {len(t)} exposures")
    bad = ~np.isfinite(t) | (t <= 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(f"exposure {k} is {t[k]:g}; exposures must be finite and positive (seconds)")
    return t


def merge_brackets(images: Sequence[Image], exposures: Sequence[float], encoding: str, gamma: float = 2.2,
                   black_level: float = 0.0, response: np.ndarray | None = None,
                   level: float = SATURATION_LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """Merge exposure brackets into linear HDR: ((H, W, 3) float32 radiance per unit exposure
    time, (H, W) bool pixels saturated in every bracket).

    Each bracket i gives the estimate x_i = linearize(img_i) / t_i. The merge is their weighted
    mean per channel, with weight w_i = h(v_i) * t_i**2, where v_i is the encoded value,
    h = :func:`hat_weight` (dark and bright values count little) and w_i = 0 in a bracket where
    the pixel is saturated (any channel at or above ``level``, :func:`saturated`). The t_i**2 factor
    is the inverse variance of x_i for noise of the same size in every bracket (quantization,
    read noise): longer exposures measure dark values better (Robertson et al. 2003). Pixels
    saturated in every bracket take the shortest exposure's estimate, and are flagged.

    InputError (one line) when there is no image, images and exposures differ in number, the
    images differ in size or kind, an exposure is not finite and positive, or :func:`linearize`
    refuses the encoding."""
    images = list(images)
    if len(images) < 1:
        raise InputError("merging brackets needs at least one image")
    for k, img in enumerate(images):
        _check_image(img, f"bracket {k}")
    t = _check_exposures(exposures, len(images))
    x = _check_level(level)
    shape, kind = images[0].pixels.shape, images[0].kind
    for k, img in enumerate(images[1:], 1):
        if img.pixels.shape != shape:
            raise InputError(f"bracket {k} is {img.pixels.shape[1]}x{img.pixels.shape[0]}, "
                             f"bracket 0 is {shape[1]}x{shape[0]}")
        if img.kind != kind:
            raise InputError(f"bracket {k} is {img.kind}, bracket 0 is {kind}")
    # sum_i w_i x_i / sum_i w_i with w_i = h_i t_i^2 and x_i = lin_i / t_i (float32: a 50 Mpixel
    # view's accumulators are 1.2 GB as it is)
    num = np.zeros(shape, np.float32)  # sum h_i t_i lin_i
    den = np.zeros(shape, np.float32)  # sum h_i t_i^2
    all_sat = np.ones(shape[:2], bool)
    shortest = int(np.argmin(t))
    fallback = None
    for k, (img, tk) in enumerate(zip(images, t)):
        lin = linearize(img, encoding, gamma, black_level, response)
        sat = saturated(img, x)
        all_sat &= sat
        if k == shortest:
            fallback = lin / np.float32(tk)
        h = np.ones(shape, np.float32) if kind == "float" else hat_weight(img.pixels)
        h[sat] = 0.0
        h *= np.float32(tk)
        num += h * lin
        h *= np.float32(tk)
        den += h
    hdr = np.divide(num, den, out=fallback, where=den > 0)
    return hdr.astype(np.float32), all_sat


def _stack_codes(stack, k: int) -> list[np.ndarray]:
    out = []
    for i, img in enumerate(stack):
        if isinstance(img, Image):
            if img.kind != "uint8":
                raise InputError(f"response calibration needs 8-bit images; stack {k} image {i} is {img.kind}")
            a = np.rint(img.pixels * 255.0).astype(np.uint8)
        else:
            a = np.asarray(img)
            if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
                raise InputError(f"response calibration needs 8-bit RGB (H, W, 3) images; stack {k} image {i} "
                                 f"is {a.dtype} {a.shape}")
        out.append(a)
    return out


def response_from_brackets(stacks, exposures: Sequence[float], method: str = "debevec") -> np.ndarray:
    """Recover an 8-bit camera's inverse response from brackets of a static scene: (256, 3)
    float32, the relative linear value of each code per RGB channel, for linearize(...,
    "response").

    ``stacks``: one bracket (a list of 8-bit :class:`Image` or uint8 (H, W, 3) RGB arrays, one per
    exposure) or several (a list of such lists, each taken at ``exposures``; they are cropped to
    the smallest height and laid side by side). ``method``: "debevec" (Debevec & Malik 1997,
    ``cv2.createCalibrateDebevec``) or "robertson" (Robertson et al. 2003,
    ``cv2.createCalibrateRobertson``).

    Normalization: a response is known only up to a scale per channel (white balance is a
    separate calibration). Each channel is scaled so that the top code (255) maps to 1, like the
    sRGB and gamma curves; the top code's own estimate is unreliable (it is the clipped bin:
    Robertson's is the mean of everything brighter), so it is extrapolated from the codes
    224..254 by a power law fitted there. Codes never seen in the brackets (Robertson leaves
    them undefined) are interpolated (log-linearly) or, below the darkest seen code, taken
    proportional to the code; the curve is then made non-decreasing by lowering any value above a
    later one. The curve is well determined only for codes that the brackets show often at
    mid-range weight; codes the brackets never show (the darkest, in most scenes) are
    extrapolated and should not be trusted.

    OpenCV's Robertson calibration needs closely spaced exposures: brackets one stop apart
    recover a gamma-2.2 curve within about 3 %, two stops apart it was off by about 20 % in
    the same test, where Debevec's stays within about 3 %. Debevec's is the default."""
    import cv2

    if method not in ("debevec", "robertson"):
        raise InputError(f"unknown response calibration method {method!r}; expected 'debevec' or 'robertson'")
    stacks = list(stacks)
    if not stacks:
        raise InputError("response calibration needs at least one bracket of images")
    if not isinstance(stacks[0], (list, tuple)):
        stacks = [stacks]
    t = _check_exposures(exposures, len(stacks[0]))
    if len(t) < 2 or np.ptp(t) <= 0:
        raise InputError("response calibration needs at least two different exposures")
    coded = []
    for k, s in enumerate(stacks):
        if not isinstance(s, (list, tuple)) or len(s) != len(t):
            raise InputError(f"stack {k} has {len(s) if isinstance(s, (list, tuple)) else '?'} images "
                             f"for {len(t)} exposures")
        c = _stack_codes(s, k)
        if any(a.shape != c[0].shape for a in c):
            raise InputError(f"the images of stack {k} differ in size")
        coded.append(c)
    h = min(c[0].shape[0] for c in coded)
    imgs = [np.ascontiguousarray(np.concatenate([c[i][:h] for c in coded], axis=1)[..., ::-1]) for i in range(len(t))]
    # Debevec fits the curve on a grid of sample pixels: 70 by default, which on an object
    # against black (a turntable capture) land mostly on the background
    cal = cv2.createCalibrateDebevec(samples=400) if method == "debevec" else cv2.createCalibrateRobertson()
    try:
        crf = cal.process(imgs, np.asarray(t, np.float32))
    except cv2.error as e:
        raise InputError(f"response calibration failed in OpenCV: {' '.join(str(e).split())[:160]}") from None
    crf = np.asarray(crf, np.float64).reshape(256, 3)[:, ::-1]  # BGR -> RGB
    return np.stack([_tidy_curve(crf[:, c]) for c in range(3)], axis=1).astype(np.float32)


def _tidy_curve(r: np.ndarray) -> np.ndarray:
    """One channel's raw curve -> finite, non-decreasing, 1 at code 255 (see
    :func:`response_from_brackets`)."""
    codes = np.arange(256, dtype=np.float64)
    ok = np.isfinite(r) & (r > 0)
    ok[255] = False  # the clipped bin
    if np.count_nonzero(ok) < 2:
        raise InputError("response calibration failed: the brackets show too few distinct codes")
    good = np.nonzero(ok)[0]
    logr = np.interp(codes, good, np.log(r[good]))
    out = np.exp(logr)
    lo = good[0]
    out[:lo] = out[lo] * codes[:lo] / max(lo, 1)  # proportional below the darkest code seen
    top = good[good >= 224]
    if len(top) >= 2:
        slope = np.polyfit(np.log(codes[top]), np.log(out[top]), 1)[0]
        out[255] = out[254] * math.exp(slope * math.log(255 / 254))
    else:
        out[255] = out[254]
    out = np.minimum.accumulate(out[::-1])[::-1]  # non-decreasing, trusting the higher codes
    return out / out[255]
