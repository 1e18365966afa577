"""The image source: a shot's files read into radiance per second of exposure (an EXR as
is, an LDR bracket merged to HDR through the response curve or OpenCV's Debevec), and the
per-sensor vignetting gain (step 6 of :mod:`acquisition.extract`)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from acquisition import hdr as hdrmod
from acquisition.camera import Camera
from acquisition.extract.shots import Shot
from acquisition.extract_options import ExtractOptions
from acquisition.imageio import (
    ImageReadError,
    ResponseCurve,
    read_codes,
    read_image,
    srgb_to_linear,
)
from acquisition.manifest import ResolvedCapture

F32 = NDArray[np.float32]


class ImageSource:
    """Reads a shot into an :class:`~acquisition.hdr.HdrImage` (radiance per second)."""

    def __init__(self, capture: ResolvedCapture, files: Callable[[str], Path],
                 options: ExtractOptions, warnings: list[str]) -> None:
        self.capture, self.files, self.opt, self.warnings = capture, files, options, warnings
        self.encoding = capture.colour.encoding
        self._curve: dict[int, ResponseCurve] = {}
        self._debevec: NDArray[np.float32] | None = None
        self._vignetting: dict[str, F32 | None] = {}
        self.methods: set[str] = set()

    def _response(self, bits: int) -> ResponseCurve:
        if bits not in self._curve:
            codes = np.arange(2**bits, dtype=np.float64) / (2**bits - 1)
            if self.encoding == "response_curve" and self.opt.hdr != "debevec":
                assert self.capture.colour.response_curve is not None
                self._curve[bits] = ResponseCurve.from_file(
                    self.files(self.capture.colour.response_curve))
            elif self.encoding == "srgb":
                self._curve[bits] = ResponseCurve(np.repeat(
                    srgb_to_linear(codes)[:, None].astype(np.float64), 3, axis=1))
            else:
                self._curve[bits] = ResponseCurve(np.repeat(codes[:, None], 3, axis=1))
        return self._curve[bits]

    def vignetting(self, sensor: Camera, sensor_id: str) -> F32 | None:
        if sensor_id not in self._vignetting:
            name = (self.opt.vignetting or {}).get(sensor_id)
            gain: F32 | None = None
            if name:
                g = read_image(self.files(name))
                if g.shape[:2] != (sensor.height, sensor.width):
                    g = np.asarray(cv2.resize(g, (sensor.width, sensor.height),
                                              interpolation=cv2.INTER_LINEAR), dtype=np.float32)
                gain = np.where(g > 1e-6, g, np.nan).astype(np.float32)
            self._vignetting[sensor_id] = gain
        return self._vignetting[sensor_id]

    def read(self, shot: Shot) -> hdrmod.HdrImage:
        opt = self.opt
        if shot.linear:
            im = shot.images[0]
            self.methods.add("linear")
            return hdrmod.from_linear(read_image(self.files(im.file)), im.exposure_s,
                                      opt.exr_saturation, opt.exr_floor)
        stack, bits = [], 8
        for im in shot.images:
            codes, bits = read_codes(self.files(im.file))
            stack.append(codes)
        times = [im.exposure_s for im in shot.images]
        if opt.hdr == "debevec":
            if bits != 8:
                raise ImageReadError("Debevec calibration needs 8-bit images")
            if self._debevec is None:
                self._debevec = hdrmod.calibrate_debevec([c.astype(np.uint8) for c in stack],
                                                         times)
                self.warnings.append("HDR by OpenCV Debevec: the response is estimated, so "
                                     "values are relative (one unknown global scale)")
            self.methods.add("debevec")
            return hdrmod.merge_debevec([c.astype(np.uint8) for c in stack], times,
                                        self._debevec, opt.saturation, opt.underexposure)
        self.methods.add("response_curve" if self.encoding == "response_curve"
                         else self.encoding)
        return hdrmod.merge_response_curve(stack, times, bits, self._response(bits),
                                           opt.saturation, opt.underexposure)
