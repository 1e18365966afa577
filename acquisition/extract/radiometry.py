"""One shot's samples: directions, pixel reads, radiometry, masks and weight (steps 4–7 of
:mod:`acquisition.extract`) for the texels its view sees and its light lights."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from acquisition import hdr as hdrmod
from acquisition.camera import Camera
from acquisition.extract.images import ImageSource
from acquisition.extract.kernels import light_kernel, shot_kernel
from acquisition.extract.report import ShotOutcome, empty_samples
from acquisition.extract.shots import Shot
from acquisition.extract.visibility import ViewGeometry
from acquisition.extract_options import ExtractOptions

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class ShotScene:
    """What a shot is seen through and lit by: its view's geometry, which of the visible
    texels its light lights, the light, and the camera (with its sensor id, for the
    vignetting map)."""

    view: ViewGeometry
    lit: NDArray[np.bool_]  # (k,) over view.idx
    light_position: NDArray[np.float64]  # (3,) rig frame
    intensity: F32  # (3,) RGB
    sensor: Camera
    sensor_id: str


def sample_shot(shot: Shot, img: hdrmod.HdrImage | None, scene: ShotScene,
                source: ImageSource, opt: ExtractOptions) -> ShotOutcome:
    """The samples of ``shot`` (its image ``img``, None where it could not be read: its
    samples are masked) and what the report counts of them."""
    vg, sensor = scene.view, scene.sensor
    sel = np.flatnonzero(scene.lit)
    entry: dict[str, Any] = {"id": shot.id, "file": shot.images[0].file, "view": shot.view,
                             "light": shot.light, "in_view": vg.n_in_view,
                             "visible": int(vg.idx.size), "lit": int(sel.size)}
    n = sel.size
    outcome = ShotOutcome(empty_samples(n), {}, vg.n_in_view, int(vg.idx.size), int(sel.size))
    count, warnings = outcome.masked, outcome.warnings
    if n == 0:
        outcome.record = {**entry, "samples": 0, "weighted": 0}
        return outcome
    wi, d2 = light_kernel(sel, vg.pos, vg.frames,
                          np.asarray(scene.light_position, dtype=np.float32))
    wo = np.take(vg.wo, sel, axis=0)
    weight = np.clip(wo[:, 2], 0.0, 1.0).astype(np.float32)
    grazing = (wi[:, 2] < opt.min_cos) | (wo[:, 2] < opt.min_cos)
    mixed = vg.mixed[sel]
    masked = {"saturated": 0, "underexposed": 0, "invalid": 0}
    if img is None:
        value = np.zeros((n, 3), np.float32)
        weight[:] = 0.0
        count["missing_image"] = n
    else:
        h, w = img.radiance.shape[:2]
        if (w, h) != (sensor.width, sensor.height):
            warnings.append(f"image {shot.id} ({shot.images[0].file}) is {w}×{h} but its "
                            f"sensor is {sensor.width}×{sensor.height}; its samples are masked")
            count["missing_image"] = n
            value = np.zeros((n, 3), np.float32)
            weight[:] = 0.0
        else:
            rad = img.radiance.reshape(-1, 3)
            gain = source.vignetting(sensor, scene.sensor_id)
            all_ok = not img.status.any()
            status = (np.zeros(1, np.uint8) if all_ok
                      else img.status.max(axis=2).reshape(-1))
            conf = None if all_ok else img.confidence.min(axis=2).reshape(-1)
            if gain is not None:
                rad = rad / gain.reshape(-1, 3)
                if conf is None:
                    status = np.zeros(rad.shape[0], np.uint8)
                    conf = np.ones(rad.shape[0], np.float32)
                    all_ok = False
                status = np.where(np.isfinite(gain).all(axis=2).reshape(-1), status,
                                  np.uint8(hdrmod.INVALID))
            # the mean of the sub-reads of the lit texels, its confidence and status
            if conf is None:
                conf = np.ones(1, np.float32)
            intensity = scene.intensity
            inten = np.where(intensity > 0, intensity, np.nan).astype(np.float32)
            value, c_t, s_t = shot_kernel(
                sel, vg.start, vg.taps, vg.tap_w, np.ascontiguousarray(rad, dtype=np.float32),
                np.ascontiguousarray(conf, dtype=np.float32),
                np.ascontiguousarray(status, dtype=np.uint8), not all_ok, d2, inten,
                hdrmod.INVALID)
            weight *= np.clip(c_t, 0.0, 1.0)
            for name, code in (("saturated", hdrmod.SATURATED),
                               ("underexposed", hdrmod.UNDEREXPOSED),
                               ("invalid", hdrmod.INVALID)):
                masked[name] = int(np.count_nonzero(s_t == code))
                count[name] = masked[name]
            weight[s_t != 0] = 0.0
            if n and masked["invalid"] > 0:
                warnings.append(f"image {shot.id} ({shot.images[0].file}): {masked['invalid']} "
                                f"of {n} samples read NaN/Inf pixels; masked")
            for name in ("saturated", "underexposed"):
                if masked[name] > 0.25 * n:
                    warnings.append(f"image {shot.id} ({shot.images[0].file}): "
                                    f"{masked[name]} of {n} samples {name}; masked")
    count["mixed"] = int(np.count_nonzero(mixed & (weight > 0)))
    weight[mixed] = 0.0
    count["grazing"] = int(np.count_nonzero(grazing & (weight > 0)))
    weight[grazing] = 0.0
    out = {"texel": vg.idx[sel].astype(np.int32), "image": np.full(n, shot.id, np.int32),
           "wi": wi, "wo": wo, "value": value.astype(np.float32, copy=False), "weight": weight}
    if not opt.keep_masked:
        good = weight > 0
        out = {k: v[good] for k, v in out.items()}
    outcome.samples = out
    outcome.record = {**entry, "samples": int(out["texel"].shape[0]),
                      "weighted": int(np.count_nonzero(weight > 0)), **masked}
    return outcome
