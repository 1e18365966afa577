"""HDR images for extraction: linear EXR as is, LDR bracket stacks merged to radiance.

Output of every function here: float32 H×W×3 RGB *radiance per second* (``linear /
exposure_s``, the scale on which a linear EXR shot at ``exposure_s`` = 1 s lives) and a
per-pixel, per-channel status (:data:`OK`, :data:`SATURATED`, :data:`UNDEREXPOSED`,
:data:`INVALID` for NaN/Inf), plus a confidence in [0, 1] (the merge's total hat weight,
clipped). Saturation and underexposure are judged on the integer *codes* of LDR images
(``code ≥ saturation · (2^bits − 1)``, ``code ≤ floor · (2^bits − 1)``), and on the values
of linear images (``value ≥ exr_saturation``) when a clip level is known.

Two ways to linearise brackets:

* ``"response_curve"``: the manifest's tabulated inverse response (absolute: it shares one
  scale across exposures, so merged radiance is comparable to an EXR capture);
* ``"debevec"``: OpenCV's ``createCalibrateDebevec`` estimates the response from one
  bracket stack (once per capture), ``createMergeDebevec`` merges every stack. The scale
  is OpenCV's (g(128) = 0), i.e. *relative*: values are right up to one global factor.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from acquisition.imageio import ResponseCurve

OK, SATURATED, UNDEREXPOSED, INVALID = 0, 1, 2, 3


@dataclass
class HdrImage:
    radiance: NDArray[np.float32]  # (H, W, 3) per second of exposure, NaN-free
    status: NDArray[np.uint8]  # (H, W, 3): OK / SATURATED / UNDEREXPOSED / INVALID
    confidence: NDArray[np.float32]  # (H, W, 3) in [0, 1]


def from_linear(image: NDArray[np.floating], exposure_s: float,
                saturation: float | None = None, floor: float | None = None) -> HdrImage:
    """A linear (EXR) image: radiance = value / exposure; NaN/Inf → INVALID (radiance 0)."""
    x = np.asarray(image, dtype=np.float32)
    status = np.zeros(x.shape, dtype=np.uint8)
    bad = ~np.isfinite(x)
    if saturation is not None:
        status[x >= saturation] = SATURATED
    if floor is not None:
        status[x <= floor] = UNDEREXPOSED
    status[bad] = INVALID
    rad = np.where(bad, np.float32(0.0), x) / np.float32(exposure_s)
    conf = (status == OK).astype(np.float32)
    return HdrImage(rad.astype(np.float32, copy=False), status, conf)


def _hat(codes: NDArray[np.integer], top: int, saturation: float, floor: float
         ) -> NDArray[np.float32]:
    """Triangle weight on codes, 0 outside (floor, saturation) · top."""
    c = codes.astype(np.float32) / np.float32(top)
    lo, hi = np.float32(floor), np.float32(saturation)
    w = np.minimum(c - lo, hi - c) / np.float32(0.5 * (hi - lo))
    return np.clip(w, 0.0, 1.0).astype(np.float32)


def merge_response_curve(codes: Sequence[NDArray[np.integer]], exposures_s: Sequence[float],
                         bits: int, response: ResponseCurve, saturation: float = 0.98,
                         floor: float = 0.005) -> HdrImage:
    """Merge an LDR bracket stack through a known inverse response (absolute scale).

    Hat weights on codes; saturated / underexposed codes get weight 0. A pixel with no
    usable code in any exposure is SATURATED if its shortest exposure is saturated, else
    UNDEREXPOSED; its radiance is that of the shortest (saturated) or longest exposure."""
    if len(codes) != len(exposures_s) or not codes:
        raise ValueError("need one exposure time per image")
    if response.levels != 2**bits:
        raise ValueError(f"{bits}-bit images need a {2**bits}-row response curve, "
                         f"got {response.levels}")
    top = 2**bits - 1
    num = np.zeros(codes[0].shape, dtype=np.float32)
    den = np.zeros(codes[0].shape, dtype=np.float32)
    for c, t in zip(codes, exposures_s, strict=True):
        w = _hat(c, top, saturation, floor)
        num += w * (response.linearise(c) / np.float32(t))
        den += w
    return _finish(num, den, codes, exposures_s, top, saturation,
                   lambda c, t: response.linearise(c) / np.float32(t))


def _finish(num: NDArray[np.float32], den: NDArray[np.float32],
            codes: Sequence[NDArray[np.integer]], exposures_s: Sequence[float], top: int,
            saturation: float, lin: object) -> HdrImage:
    order = np.argsort(exposures_s)
    short, long_ = int(order[0]), int(order[-1])
    sat_short = codes[short] >= saturation * top
    status = np.zeros(num.shape, dtype=np.uint8)
    usable = den > 1e-6
    status[~usable & sat_short] = SATURATED
    status[~usable & ~sat_short] = UNDEREXPOSED
    fallback = np.where(sat_short, lin(codes[short], exposures_s[short]),  # type: ignore[operator]
                        lin(codes[long_], exposures_s[long_]))  # type: ignore[operator]
    rad = np.where(usable, num / np.maximum(den, np.float32(1e-12)), fallback)
    conf = np.clip(den, 0.0, 1.0).astype(np.float32)
    return HdrImage(rad.astype(np.float32), status, conf)


def calibrate_debevec(codes: Sequence[NDArray[np.uint8]], exposures_s: Sequence[float],
                      samples: int = 70, lambda_: float = 10.0) -> NDArray[np.float32]:
    """OpenCV Debevec response (256, 1, 3), RGB order, from one 8-bit bracket stack."""
    if any(c.dtype != np.uint8 for c in codes):
        raise ValueError("Debevec calibration needs 8-bit images")
    cal = cv2.createCalibrateDebevec(samples, lambda_, False)
    imgs = [np.ascontiguousarray(c) for c in codes]
    times = np.asarray(exposures_s, dtype=np.float32)
    return np.asarray(cal.process(imgs, times), dtype=np.float32)


def merge_debevec(codes: Sequence[NDArray[np.uint8]], exposures_s: Sequence[float],
                  response: NDArray[np.float32], saturation: float = 0.98,
                  floor: float = 0.005) -> HdrImage:
    """Merge an 8-bit stack with OpenCV's ``MergeDebevec`` (relative scale); the status
    of each pixel comes from the codes as in :func:`merge_response_curve`."""
    merge = cv2.createMergeDebevec()
    imgs = [np.ascontiguousarray(c, dtype=np.uint8) for c in codes]
    times = np.asarray(exposures_s, dtype=np.float32)
    rad = np.asarray(merge.process(imgs, times, response), dtype=np.float32)
    top = 255
    den = np.zeros(codes[0].shape, dtype=np.float32)
    for c in codes:
        den += _hat(c, top, saturation, floor)
    table = np.exp(response.reshape(256, 3)).astype(np.float32)

    def lin(c: NDArray[np.integer], t: float) -> NDArray[np.float32]:
        out = np.empty(c.shape, dtype=np.float32)
        for k in range(3):
            out[..., k] = table[c[..., k].astype(np.int64), k] / np.float32(t)
        return out

    hdr = _finish(rad * np.maximum(den, 1e-6), den, codes, exposures_s, top, saturation, lin)
    hdr.radiance[~np.isfinite(hdr.radiance)] = 0.0
    return hdr
