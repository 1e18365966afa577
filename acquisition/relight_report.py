"""The held-out section of a fit's report: the held-out images relit as a viewer shows them.

The material relit on the registered mesh (:mod:`acquisition.relight`) from the registered
cameras, against the photographs: per image the relative RMS and L1 over the pixels where
the mesh is hit and the photo or the prediction is non-zero, their median and p90, and a
picture ``heldout/<view>_<light>.png`` (photo | prediction | error map) handed to
``put_image``. What cannot be relit becomes a warning, never an error: this is a report
section, not the fit.

The caller (the ``fit`` job) finds the registration and the capture; this module only
computes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from acquisition import relight as R
from acquisition.extract import ExtractOptions, ImageSource, group_shots
from acquisition.manifest import ResolvedCapture

if TYPE_CHECKING:
    from acquisition.registration import Registered

#: At most this many held-out images are relit per fit (the first by manifest index).
MAX_RELIT_IMAGES = 8
#: Rays per pixel side when relighting (2 → 4 rays per pixel).
RELIT_SUPERSAMPLE = 2
#: Photos larger than this are relit at an integer reduction (block means) below it: on
#: 2 shared cores a 1 MP image at 2×2 rays per pixel took 16 s (8 s of it ray casting).
MAX_RELIT_PIXELS = 500_000

#: ``put_image(name, png, meta)`` stores one picture of the report
PutImage = Callable[[str, bytes, dict[str, Any]], None]

METHOD = ("the material relit on the registered mesh from the registered cameras (bilinear "
          "texel taps, cast shadows, value·I/d²); errors over the pixels where the mesh is "
          "hit and the photo or prediction is non-zero")


def relit_heldout(
    predict: R.Predict,
    reg: Registered,
    capture: ResolvedCapture,
    local: Callable[[str], Any],
    holdout_images: Iterable[int],
    n_texels: int,
    *,
    options: ExtractOptions | None = None,
    put_image: PutImage,
    check: Callable[[], None] = lambda: None,
    progress: Callable[[str], None] = lambda msg: None,
) -> tuple[dict[str, Any] | None, list[str]]:
    """The relit section of the report (None when no image could be relit) and warnings.

    ``reg`` is the registration as read back (mesh with its atlas, texel map, cameras),
    ``capture`` the capture with the registered poses and lenses, ``local(file)`` the local
    path of one of its files, ``options`` the extraction's (its image choice and
    vignetting). ``check()`` runs before each image (it may raise to cancel),
    ``progress(message)`` after it."""
    opts = options if options is not None else ExtractOptions.from_params({})
    mesh, texels = reg.mesh, reg.texels
    if mesh.triangle_uvs is None:
        return None, ["held-out images not relit: the registered mesh has no atlas (UVs)"]
    if len(texels) != n_texels:
        return None, [f"held-out images not relit: the registration's texel map has "
                      f"{len(texels)} texels, the sample store {n_texels}"]
    cams = {v: {"K": c.K, "cam_from_world": c.cam_from_world, "width": c.width,
                "height": c.height, "distortion": c.distortion}
            for v, c in reg.cameras.items() if c.registered and c.cam_from_world is not None}
    surface = R.Surface(mesh.vertices, mesh.triangles, mesh.triangle_uvs, texels)
    warnings: list[str] = []
    per: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    shots = {s.id: s for s in group_shots(capture, opts.prefer)}
    source = ImageSource(capture, local, opts, warnings)
    wanted = sorted(holdout_images)
    missing = [i for i in wanted if i not in shots or shots[i].view not in cams]
    if missing:
        warnings.append(f"held-out images {missing} not relit: not in the registered capture")
    todo = [shots[i] for i in wanted if i not in missing][:MAX_RELIT_IMAGES]
    for n, shot in enumerate(todo):
        check()
        entry = _relit_image(predict, surface, capture, source, shot, cams[shot.view],
                             put_image, warnings)
        if entry is not None:
            per.append(entry)
        progress(f"relit held-out image {n + 1}/{len(todo)}")
    if not per:
        return None, warnings or ["held-out images not relit: none could be"]
    return summary(per, time.perf_counter() - t0), warnings


def _relit_image(predict: R.Predict, surface: R.Surface, capture: ResolvedCapture,
                 source: ImageSource, shot: Any, cam: Mapping[str, Any], put_image: PutImage,
                 warnings: list[str]) -> dict[str, Any] | None:
    """One held-out image relit and compared (None, with a warning, when it cannot be)."""
    im = shot.images[0]
    lpos = capture.light_position(im)
    if lpos is None:
        warnings.append(f"held-out image {shot.id} not relit: its light has no position")
        return None
    photo = source.read(shot).radiance.astype(np.float64)
    w, h = int(cam["width"]), int(cam["height"])
    if photo.shape[:2] != (h, w):
        warnings.append(f"held-out image {shot.id} not relit: it is "
                        f"{photo.shape[1]}×{photo.shape[0]}, its camera {w}×{h}")
        return None
    gain = source.vignetting(SimpleNamespace(width=w, height=h),  # type: ignore[arg-type]
                             capture.sensor_of(shot.view).id)
    if gain is not None:
        photo = np.nan_to_num(photo / gain, nan=0.0, posinf=0.0)
    factor = max(1, math.ceil(math.sqrt(w * h / MAX_RELIT_PIXELS)))
    cam, photo = R.reduce_camera(cam, factor), R.reduce_image(photo, factor)
    intensity = np.asarray(capture.lights[shot.light].intensity, dtype=np.float64)
    pred, hit = R.relight(surface, cam, np.asarray(lpos, dtype=np.float64), intensity,
                          predict, supersample=RELIT_SUPERSAMPLE)
    mask = hit & ((np.abs(photo).sum(axis=2) > 0) | (np.abs(pred).sum(axis=2) > 0))
    err = R.image_error(pred, photo, mask)
    name = f"heldout/{shot.view}_{shot.light}.png"
    put_image(name, R.encode_png(R.side_by_side(photo, pred, mask)),
              {"image": shot.id, "view": shot.view, "light": shot.light})
    return {"image": shot.id, "view": shot.view, "light": shot.light, "file": im.file,
            "pixels": int(mask.sum()), "reduction": factor, **err, "artifact": name}


def summary(per: list[dict[str, Any]], seconds: float) -> dict[str, Any]:
    """The section from its per-image entries: medians and p90s of the errors."""

    def stat(key: str, q: float) -> float | None:
        v = np.array([e[key] for e in per], dtype=np.float64)
        v = v[np.isfinite(v)]
        return float(np.percentile(v, q)) if v.size else None

    return {"images": per, "rel_rms_median": stat("rel_rms", 50),
            "rel_rms_p90": stat("rel_rms", 90), "rel_l1_median": stat("rel_l1", 50),
            "rel_l1_p90": stat("rel_l1", 90), "supersample": RELIT_SUPERSAMPLE,
            "max_images": MAX_RELIT_IMAGES, "seconds": seconds, "method": METHOD}
