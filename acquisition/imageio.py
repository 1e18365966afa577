"""Image I/O for captures: EXR through the OpenEXR 3.5 bindings, PNG/JPEG/TIFF (8/16-bit)
through OpenCV, linearisation of LDR codes (sRGB or a tabulated response curve), and the
inspection that ``commit`` runs on every image (decodable, size, NaN/Inf, bit depth).

Arrays are float32, H×W×3, RGB order, row 0 at the top of the image. EXR values are linear.
LDR values are codes / (2^bits − 1) in [0, 1] unless linearised.

HDR merging of LDR brackets: :func:`merge_brackets` is the seam (a hat-weighted average of
linearised exposures); issue 5 may swap in OpenCV's Debevec calibration.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import OpenEXR
from numpy.typing import NDArray

from acquisition.manifest import Problem

FloatImage = NDArray[np.float32]
EXR_SUFFIXES = {".exr"}
LDR_SUFFIXES = {".png", ".jpg", ".jpeg", ".tif", ".tiff"}


class ImageReadError(ValueError):
    """An image that cannot be decoded; the message says why in words."""


# ----------------------------------------------------------------------------- response


def srgb_to_linear(x: NDArray[np.floating]) -> NDArray[np.float32]:
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: NDArray[np.floating]) -> NDArray[np.float32]:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055).astype(np.float32)


@dataclass(frozen=True)
class ResponseCurve:
    """Inverse camera response: ``linear[code, channel]`` for each code 0..N−1 (N = 256 or
    65536). Linear values share one scale across exposures: radiance ∝ linear / exposure_s.
    Stored as CSV, one row per code, three columns R,G,B."""

    linear: NDArray[np.float64]  # (N, 3), non-decreasing per channel

    def __post_init__(self) -> None:
        if self.linear.ndim != 2 or self.linear.shape[1] != 3 or self.linear.shape[0] < 2:
            raise ValueError(f"response curve must be N×3, got {self.linear.shape}")
        if np.any(np.diff(self.linear, axis=0) < 0):
            raise ValueError("response curve must be non-decreasing in every channel")

    @property
    def levels(self) -> int:
        return int(self.linear.shape[0])

    @classmethod
    def from_file(cls, path: str | Path) -> ResponseCurve:
        p = Path(path)
        if p.suffix == ".npy":
            return cls(np.load(p).astype(np.float64))
        return cls(np.loadtxt(p, delimiter=",", ndmin=2, comments="#").astype(np.float64))

    def to_file(self, path: str | Path) -> None:
        np.savetxt(path, self.linear, delimiter=",", fmt="%.9g", header="R,G,B linear per code")

    def linearise(self, codes: NDArray[np.integer]) -> NDArray[np.float32]:
        """Integer codes H×W×3 (RGB) → linear float32."""
        c = np.clip(codes.astype(np.int64), 0, self.levels - 1)
        out = np.empty(c.shape, dtype=np.float32)
        for k in range(3):
            out[..., k] = self.linear[c[..., k], k]
        return out

    def encode(self, linear: NDArray[np.floating]) -> NDArray[np.int64]:
        """Linear → nearest code (the forward response, for rendering LDR images)."""
        lin = np.asarray(linear, dtype=np.float64)
        out = np.empty(lin.shape, dtype=np.int64)
        for k in range(3):
            curve = self.linear[:, k]
            # midpoints between consecutive codes decide the rounding
            mids = 0.5 * (curve[1:] + curve[:-1])
            out[..., k] = np.searchsorted(mids, lin[..., k], side="right")
        return out

    @classmethod
    def synthetic(cls, levels: int = 256, gammas: Sequence[float] = (2.2, 2.3, 2.4),
                  knee: float = 0.6) -> ResponseCurve:
        """A known, smooth, channel-specific response: f(x) = (1+a)·y/(y+a), y = x^(1/γ)."""
        f = np.linspace(0.0, 1.0, levels)
        cols = []
        for g in gammas:
            y = knee * f / (1.0 + knee - f)
            cols.append(y**g)
        return cls(np.stack(cols, axis=1))


# ----------------------------------------------------------------------------- reading


def _read_exr(path: Path) -> FloatImage:
    try:
        exr = OpenEXR.File(str(path))
        channels = exr.channels()
    except Exception as exc:  # the bindings raise RuntimeError/ValueError with C messages
        msg = str(exc).replace(str(path), path.name)  # no server paths in messages
        raise ImageReadError(f"not a readable EXR file (truncated or corrupt): {msg}") from None
    if "RGB" in channels:
        rgb = np.asarray(channels["RGB"].pixels)
    elif "RGBA" in channels:
        rgb = np.asarray(channels["RGBA"].pixels)[..., :3]
    elif all(c in channels for c in ("R", "G", "B")):
        rgb = np.stack([np.asarray(channels[c].pixels) for c in ("R", "G", "B")], axis=-1)
    elif "Y" in channels:
        y = np.asarray(channels["Y"].pixels)
        rgb = np.stack([y, y, y], axis=-1)
    else:
        raise ImageReadError(f"EXR has no R,G,B or Y channels (has {sorted(channels)})")
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ImageReadError(f"EXR pixel array has unexpected shape {rgb.shape}")
    if rgb.dtype.kind not in "fu":
        raise ImageReadError(f"EXR pixel type {rgb.dtype} is not supported")
    return np.ascontiguousarray(rgb, dtype=np.float32)


def _read_ldr_codes(path: Path) -> tuple[NDArray[np.integer], int]:
    """Returns RGB codes H×W×3 and the bit depth (8 or 16)."""
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        raise ImageReadError("file is empty")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ImageReadError(f"OpenCV cannot decode this {path.suffix.lower()} file "
                             "(truncated, corrupt, or not that format)")
    if img.dtype == np.uint8:
        bits = 8
    elif img.dtype == np.uint16:
        bits = 16
    else:
        raise ImageReadError(f"pixel type {img.dtype} is not supported; LDR images must be "
                             "8 or 16 bit unsigned (use EXR for floating point)")
    if img.ndim == 2:
        img = np.stack([img, img, img], axis=-1)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    else:
        raise ImageReadError(f"unsupported channel count {img.shape[2]}")
    return np.asarray(img, dtype=np.uint8 if bits == 8 else np.uint16), bits


def read_image(path: str | Path, encoding: str = "linear",
               response: ResponseCurve | None = None) -> FloatImage:
    """Read an image as float32 H×W×3 RGB.

    EXR: linear values as stored. LDR: ``encoding='linear'`` → codes/(2^bits−1);
    ``'srgb'`` → inverse sRGB of that; ``'response_curve'`` → ``response`` applied to the
    integer codes (a 16-bit image needs a 65536-row curve). ``'encoded'`` returns
    codes/(2^bits−1) without linearising.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in EXR_SUFFIXES:
        return _read_exr(p)
    if suffix not in LDR_SUFFIXES:
        raise ImageReadError(f"unsupported image type {suffix!r}")
    codes, bits = _read_ldr_codes(p)
    if encoding == "response_curve":
        if response is None:
            raise ValueError("encoding 'response_curve' needs a ResponseCurve")
        if response.levels != 2**bits:
            raise ImageReadError(f"{bits}-bit image needs a response curve with {2**bits} "
                                 f"rows, got {response.levels}")
        return response.linearise(codes)
    scaled = (codes.astype(np.float32) / np.float32(2**bits - 1)).astype(np.float32)
    if encoding in ("linear", "encoded"):
        return scaled
    if encoding == "srgb":
        return srgb_to_linear(scaled)
    raise ValueError(f"unknown encoding {encoding!r}")


def read_codes(path: str | Path) -> tuple[NDArray[np.integer], int]:
    """Raw integer codes (RGB) and bit depth of an LDR image."""
    return _read_ldr_codes(Path(path))


# ----------------------------------------------------------------------------- writing


def write_exr(path: str | Path, rgb: NDArray[np.floating], half: bool = False) -> None:
    """Write H×W×3 linear RGB as a scanline, ZIP-compressed EXR (float32 or half)."""
    arr = np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"expected H×W×3, got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float16 if half else np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"RGB": arr}).write(str(path))


def write_ldr(path: str | Path, codes: NDArray[np.integer], bits: int = 8) -> None:
    """Write integer RGB codes as PNG/TIFF (8 or 16 bit) or JPEG (8 bit)."""
    dtype = np.uint8 if bits == 8 else np.uint16
    arr: NDArray[np.unsignedinteger] = np.clip(np.asarray(codes), 0, 2**bits - 1).astype(dtype)
    bgr = cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    params: list[int] = []
    if Path(path).suffix.lower() == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"OpenCV could not write {path}")


# ----------------------------------------------------------------------------- HDR seam


def merge_brackets(images: Sequence[FloatImage], exposures_s: Sequence[float],
                   saturation: float = 0.98, floor: float = 0.002) -> FloatImage:
    """Merge linearised LDR exposures into radiance-per-second (same scale as EXR/exposure).

    Hat weights on the linear value: pixels near ``saturation`` or below ``floor`` count
    little; a pixel saturated in every exposure takes the shortest exposure's value.
    """
    if len(images) != len(exposures_s) or not images:
        raise ValueError("need one exposure time per image")
    num = np.zeros_like(images[0], dtype=np.float64)
    den = np.zeros_like(images[0], dtype=np.float64)
    for img, t in zip(images, exposures_s, strict=True):
        x = np.asarray(img, dtype=np.float64)
        w = np.clip(np.minimum(x - floor, saturation - x) / (0.5 * saturation), 0.0, 1.0)
        num += w * x / t
        den += w
    shortest = int(np.argmin(exposures_s))
    fallback = np.asarray(images[shortest], dtype=np.float64) / exposures_s[shortest]
    out = np.where(den > 1e-9, num / np.maximum(den, 1e-12), fallback)
    return out.astype(np.float32)


# ----------------------------------------------------------------------------- inspection


def inspect_image(path: str | Path, expected_size: tuple[int, int] | None = None, *,
                  file: str | None = None, field: str = "file",
                  sensor: str | None = None) -> list[Problem]:
    """What ``commit`` checks on one image. ``expected_size`` is the sensor's (width, height).

    ``file``/``field`` name the image in the problems (e.g. ``"images/v0.exr"``,
    ``"images[3].file"``); ``sensor`` names the sensor in a size mismatch.
    """
    p = Path(path)
    name = file if file is not None else p.name
    suffix = p.suffix.lower()
    if not p.is_file():
        return [Problem(file=name, field=field, reason="file is missing")]
    if suffix not in EXR_SUFFIXES | LDR_SUFFIXES:
        return [Problem(file=name, field=field, reason=f"unsupported image type {suffix!r} "
                        "(EXR, PNG, JPEG or TIFF)")]
    try:
        if suffix in EXR_SUFFIXES:
            img = _read_exr(p)
        else:
            codes, _bits = _read_ldr_codes(p)
            img = codes.astype(np.float32)
    except ImageReadError as exc:
        return [Problem(file=name, field=field, reason=str(exc))]
    problems: list[Problem] = []
    h, w = img.shape[:2]
    if expected_size is not None and (w, h) != tuple(expected_size):
        who = f"sensor {sensor!r}" if sensor else "its sensor"
        problems.append(Problem(file=name, field=field, reason=f"image is {w}×{h} pixels but "
                                f"{who} is {expected_size[0]}×{expected_size[1]}"))
    if suffix in EXR_SUFFIXES:
        n_nan = int(np.isnan(img).any(axis=2).sum())
        n_inf = int(np.isinf(img).any(axis=2).sum())
        if n_nan or n_inf:
            problems.append(Problem(file=name, field=field, reason=f"{n_nan} pixel(s) with NaN "
                                    f"and {n_inf} with Inf (of {w * h})"))
    return problems
