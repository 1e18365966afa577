"""Per-view registration images: which file, an 8-bit grey rendition for SIFT, a mask.

One image per view: the capture's registration image for the view (all lights on), else
the best-exposed of the view's images (HDR: the brightest; LDR: the most pixels that are
neither black nor clipped). Masks come from thresholding the dark background (relative to
the 99.5th-percentile luminance and above the border's noise, holes filled, specks
removed) or from supplied mask files (``role: mask``, file stem = view id or
``<view id>_…``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from acquisition.imageio import EXR_SUFFIXES, ImageReadError, read_image
from acquisition.manifest import ResolvedCapture
from acquisition.registration.errors import RegistrationError

FileMap = Callable[[str], Path]
Mask = NDArray[np.bool_]


@dataclass
class ViewImage:
    view: str
    file: str  # capture-relative path
    grey: NDArray[np.uint8]  # H×W tone-mapped luminance for SIFT
    mask: Mask  # H×W object mask
    luminance: NDArray[np.float32]  # H×W as read (linear for EXR, codes/max for LDR)


def _luminance(path: Path) -> NDArray[np.float32]:
    enc = "linear" if path.suffix.lower() in EXR_SUFFIXES else "encoded"
    img = read_image(path, encoding=enc)
    lum = img @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    return np.nan_to_num(lum, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


def _exposure_score(lum: NDArray[np.float32], hdr: bool) -> float:
    if hdr:
        return float(np.percentile(lum, 99.0))
    return float(np.mean((lum > 0.03) & (lum < 0.97)))


def pick_registration_file(capture: ResolvedCapture, view: str, files: FileMap) -> str:
    """The capture-relative path of the image used to register ``view``."""
    regs = [r for r in capture.registration_images if r.view == view]
    if regs:
        regs.sort(key=lambda r: (r.lights is not None, r.file))
        return regs[0].file
    cands = [im.file for im in capture.images if im.view == view]
    if not cands:
        raise RegistrationError(f"view {view!r} has no image to register it with",
                                reason="bad_input", stage="images", details={"view": view})
    if len(cands) == 1:
        return cands[0]
    scores = []
    for f in cands:
        p = files(f)
        scores.append(_exposure_score(_luminance(p), p.suffix.lower() in EXR_SUFFIXES))
    return cands[int(np.argmax(scores))]


def tone_map(lum: NDArray[np.float32], hdr: bool) -> NDArray[np.uint8]:
    """8-bit grey for SIFT: HDR scaled by its 99.5th percentile, gamma 1/2.2."""
    if hdr:
        ref = float(np.percentile(lum[lum > 0], 99.5)) if np.any(lum > 0) else 1.0
        x = np.clip(lum / max(ref, 1e-12), 0.0, 1.0) ** (1.0 / 2.2)
    else:
        x = np.clip(lum, 0.0, 1.0)
    return np.round(x * 255.0).astype(np.uint8)


def background_noise(lum: NDArray[np.float32], ref: float) -> float:
    """Noise level of a dark background from the image's border (a frame 2 % wide): the
    99th percentile of its dark pixels (below 5 % of ``ref``), so an object that reaches
    into the frame does not count as noise; 0 when under a quarter of the frame is dark."""
    b = max(2, round(0.02 * min(lum.shape)))
    frame = np.concatenate([lum[:b].ravel(), lum[-b:].ravel(), lum[:, :b].ravel(),
                            lum[:, -b:].ravel()])
    dark = frame[frame <= 0.05 * ref]
    if frame.size == 0 or dark.size < 0.25 * frame.size:
        return 0.0
    return float(np.percentile(dark, 99.0))


def threshold_mask(lum: NDArray[np.float32], threshold: float) -> Mask:
    """Object mask against a dark background: lum > max(threshold · p99.5, 2 × the
    background's noise level), holes filled, specks (components under 0.5 % of the largest)
    dropped. The relative part stays small because p99.5 sits on specular highlights, and
    surfaces seen or lit at grazing angles are dark (a coaxial light darkens the rims)."""
    ref = float(np.percentile(lum[lum > 0], 99.5)) if np.any(lum > 0) else 0.0
    if ref <= 0:
        return np.zeros(lum.shape, dtype=bool)
    m = lum > max(threshold * ref, 2.0 * background_noise(lum, ref))
    # a 3×3 closing, outside the image counting as background (scipy's binary_closing with
    # border_value=0, the same pixels; OpenCV's integer min/max is 30× faster, exact and
    # the same for any thread count)
    box = np.ones((3, 3), np.uint8)
    m = cv2.erode(cv2.dilate(m.astype(np.uint8), box, borderType=cv2.BORDER_CONSTANT,
                             borderValue=0), box, borderType=cv2.BORDER_CONSTANT,
                  borderValue=0).astype(bool)
    m = ndimage.binary_fill_holes(m)
    lab, n = ndimage.label(m)
    if n > 1:
        sizes = np.bincount(lab.ravel())[1:]
        keep = np.flatnonzero(sizes >= 0.005 * sizes.max()) + 1
        m = np.isin(lab, keep)
    return np.asarray(m, dtype=bool)


def mask_files(capture: ResolvedCapture) -> dict[str, str]:
    """Supplied masks by view id (files with role ``mask``)."""
    out: dict[str, str] = {}
    views = set(capture.views)
    for path, entry in capture.files.items():
        if entry.role != "mask":
            continue
        stem = PurePosixPath(path).stem
        for v in views:
            if stem == v or stem.startswith(v + "_"):
                out.setdefault(v, path)
    return out


def load_view_images(capture: ResolvedCapture, views: list[str], files: FileMap,
                     mask_mode: str, mask_threshold: float) -> dict[str, ViewImage]:
    supplied = mask_files(capture) if mask_mode in ("auto", "files") else {}
    if mask_mode == "files":
        missing = [v for v in views if v not in supplied]
        if missing:
            raise RegistrationError(f"masks='files' but views {missing[:5]} have no mask file "
                                    "(role 'mask', named after the view id)",
                                    reason="bad_input", stage="images")
    out: dict[str, ViewImage] = {}
    for v in views:
        rel = pick_registration_file(capture, v, files)
        path = files(rel)
        try:
            lum = _luminance(path)
        except ImageReadError as exc:
            raise RegistrationError(f"cannot read registration image {rel!r}: {exc}",
                                    reason="bad_input", stage="images",
                                    details={"file": rel}) from None
        hdr = path.suffix.lower() in EXR_SUFFIXES
        sensor = capture.sensor_of(v)
        if lum.shape != (sensor.height, sensor.width):
            raise RegistrationError(
                f"registration image {rel!r} is {lum.shape[1]}×{lum.shape[0]} px but sensor "
                f"{sensor.id!r} is {sensor.width}×{sensor.height}", reason="bad_input",
                stage="images", details={"file": rel})
        if v in supplied:
            raw = cv2.imread(str(files(supplied[v])), cv2.IMREAD_GRAYSCALE)
            if raw is None or raw.shape != lum.shape:
                raise RegistrationError(f"mask {supplied[v]!r} is unreadable or not the "
                                        "image's size", reason="bad_input", stage="images")
            mask = raw > 127
        else:
            mask = threshold_mask(lum, mask_threshold)
        out[v] = ViewImage(view=v, file=rel, grey=tone_map(lum, hdr), mask=mask,
                           luminance=lum)
    return out
