"""Fidelity of the capture → material chain against a renderer's own ground truth.

Used by ``bench/fidelity.py`` (the error budget of issue 11) and by the fidelity tests.
The ground truth is any :class:`acquisition.synthetic.GroundTruth`-like object: the
project's ray-cast captures, or the independent physically based ones of
``tests.support.pbr`` whose ``brdf`` is Mitsuba's own ``bsdf.eval``.

Levels of the budget, by oracle substitution (each adds one real stage):

* ``capacity`` — true geometry (the ground truth's UV charts as the texel map), and the
  sample values replaced by the true BRDF · cos θi at the very (texel, ωi, ωo) the
  extraction produced: what the model can represent from this angular coverage.
* ``extraction`` — true geometry, the extracted samples: adds radiometry, visibility,
  footprints, interreflections and noise.
* ``chain`` — the registration's own mesh, atlas and (for SfM) poses, extracted samples:
  the real chain, as the service runs it.

Metrics (all on data the fit never saw where that matters):

* **BRDF error**: per texel, the relative RMS of the predicted against the true BRDF over
  the texel's observed (ωi, ωo) (training and held-out rows), the texel mapped to the
  ground-truth surface by its closest point and the directions through the world frame;
  the truth is averaged over 2×2 points of the texel's cell (a texel a pixel wide measures
  that average, not the texture at its centre); the median over up to 3 000 seeded texels,
  also per material region when the ground truth has regions.
  ``off_slice`` evaluates random hemisphere pairs (θ < 70°) instead: what a coaxial rig
  does not observe.
* **Relighting error**: each held-out image predicted by relighting the material on the
  level's mesh (pixel-centre rays, nearest texel, cast shadows on that mesh, ``value · I /
  d²``) against the photograph, over the object's pixels (the ground truth's hit mask):
  relative RMS ``sqrt(Σ(p − y)² / Σ y²)`` and relative L1 per image, their median and
  90th percentile over the held-out images. Each pixel is the mean of 3×3 stratified rays,
  as a photo integrates its pixel (pixel centres alone put 85–100 % of the oracle's squared
  error into the 1 % of pixels on sharp highlights).
* **negative**: the fraction of predicted BRDF entries (RGB) below zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
from numpy.typing import NDArray

from acquisition import relight as R
from acquisition.extract import ExtractOptions, extract, with_cameras
from acquisition.imageio import read_image
from acquisition.manifest import ResolvedCapture, parse_manifest, resolve
from acquisition.samples_store import SampleStore
from acquisition.synthetic_texels import texel_map_from_ground_truth
from acquisition.texels import TexelMap
from fitting.samples import Samples

F64 = NDArray[np.float64]
Predict = Callable[[NDArray[np.int64], NDArray[np.floating], NDArray[np.floating]], F64]


# ============================================================================ sizes

#: Physically based captures (``tests.support.pbr``) of the budget: ``ci`` is what the
#: fidelity tests use (seconds to render), ``medium`` the issue's captures.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "ci": {
        "dome": {"n_views": 20, "n_lights": 5, "image_size": 128, "spp": 16,
                 "holdout_every": 6, "holdout_spp": 64},
        "planar": {"n_views": 9, "n_lights": 6, "image_size": 112, "spp": 16,
                   "holdout_every": 6, "holdout_spp": 64},
        "coaxial": {"n_views": 24, "image_size": 128, "spp": 16, "holdout_every": 5,
                    "holdout_spp": 64},
    },
    "medium": {
        "dome": {"n_views": 24, "n_lights": 16, "image_size": 160, "spp": 32,
                 "holdout_every": 9, "holdout_spp": 256},
        "coaxial": {"n_views": 60, "image_size": 256, "spp": 32, "holdout_every": 8,
                    "holdout_spp": 256},
        "planar": {"n_views": 13, "n_lights": 16, "image_size": 128, "spp": 32,
                   "holdout_every": 9, "holdout_spp": 256},
    },
}
#: Texel side in pixel footprints per size: ``ci`` texels of 2×2 pixels (a quarter of the
#: unknowns, the same samples per texel), ``medium`` the registration's default.
FOOTPRINT = {"ci": 2.0, "medium": 1.0}


# ============================================================================ capture + geometry


def load_capture(manifest: Path) -> ResolvedCapture:
    m, problems = parse_manifest(manifest.read_bytes())
    assert m is not None, problems
    return resolve(m)


def files_of(manifest: Path) -> Callable[[str], Path]:
    root = manifest.parent
    return lambda rel: root / rel


@dataclass
class Geometry:
    """What one level of the budget knows of the surface and the cameras."""

    name: str
    capture: ResolvedCapture  # with the poses (and sensors) this level uses
    vertices: F64
    triangles: NDArray[np.int64]
    triangle_uvs: F64  # (F, 3, 2) v up, the atlas the texel map rasterises
    texels: TexelMap
    report: dict[str, Any] = field(default_factory=dict)
    _surface: Any = field(default=None, repr=False)

    @property
    def surface(self) -> R.Surface:
        """The production relighting's view of this level's mesh and atlas."""
        if self._surface is None:
            self._surface = R.Surface(self.vertices, self.triangles, self.triangle_uvs,
                                      self.texels)
        return self._surface  # type: ignore[no-any-return]

    def scene(self) -> o3d.t.geometry.RaycastingScene:
        return self.surface.scene()

    def texel_taps(self, prim: NDArray[np.int64], bary: F64) -> tuple[NDArray[np.int64], F64]:
        """Bilinear taps of the atlas at surface points (:meth:`acquisition.relight.Surface.texel_taps`)."""
        return self.surface.texel_taps(prim, bary)

    @property
    def size(self) -> float:
        return self.surface.size


def true_geometry(gt: Any, capture: ResolvedCapture, atlas: int) -> Geometry:
    """The ground truth's mesh and UV charts rasterised at ``atlas`` × ``atlas``; exact poses."""
    texels = texel_map_from_ground_truth(gt, atlas)
    poses = {v: np.asarray(c["cam_from_world"], dtype=np.float64) for v, c in gt.cameras.items()
             if v in capture.views}  # held-out coaxial views are not in the manifest
    return Geometry("true", with_cameras(capture, poses), np.asarray(gt.vertices),
                    np.asarray(gt.triangles, dtype=np.int64), np.asarray(gt.triangle_uvs),
                    texels)


def auto_atlas(gt: Any, capture: ResolvedCapture, texel_footprint: float = 1.0) -> int:
    """The ground-truth charts' raster size that gives the texel count the registration's
    automatic atlas aims at (``acquisition.registration.texel_size``), so that the true and
    the registered geometry are compared at the same texel size."""
    from acquisition.registration.geometry import Camera
    from acquisition.registration.texel_size import refit_side, texel_budget

    cams = {v: Camera(K=np.asarray(c["K"]), distortion=np.zeros(4),
                      cam_from_world=np.asarray(c["cam_from_world"]), width=int(c["width"]),
                      height=int(c["height"])) for v, c in gt.cameras.items()
            if v in capture.views}
    poses = {v: c.cam_from_world for v, c in cams.items()}
    cap = with_cameras(capture, poses)
    shots = [(im.view, cap.light_position(im)) for im in cap.images]
    budget = texel_budget(np.asarray(gt.vertices), np.asarray(gt.triangles), cams, shots,
                          texel_footprint=texel_footprint)
    side = int(budget["atlas_resolution"])
    got = len(texel_map_from_ground_truth(gt, side))
    return refit_side(int(budget["texels"]), got, side)


def registered_geometry(capture: ResolvedCapture, manifest: Path, **options: Any) -> Geometry:
    """Registration as the ``register`` job runs it (its defaults unless ``options`` say)."""
    from acquisition.registration import RegistrationOptions, register

    reg = register(capture, files_of(manifest), RegistrationOptions.from_params(options))
    poses = {v: c.cam_from_world for v, c in reg.cameras.items()
             if c.registered and c.cam_from_world is not None}
    cap = with_cameras(capture, poses)
    cap = replace(cap, images=[im for im in cap.images if im.view in poses])
    assert reg.mesh.triangle_uvs is not None
    return Geometry("registered", cap, reg.mesh.vertices, reg.mesh.triangles.astype(np.int64),
                    reg.mesh.triangle_uvs, reg.texels, report=reg.report)


def extract_store(geom: Geometry, manifest: Path, out: Path, **options: Any) -> SampleStore:
    opts = ExtractOptions.from_params({"holdout_fraction": 0.15, "dense": False, **options})
    extract(geom.capture, geom.texels, geom.vertices, geom.triangles, files_of(manifest), out,
            opts)
    return SampleStore.open(out)


# ============================================================================ truth per texel


@dataclass
class TexelTruth:
    """Each texel of a level's texel map on the ground-truth surface."""

    uv: F64  # (T, 2) ground-truth UV of the closest surface point to the texel centre
    cell_uv: F64  # (T, J, 2) UVs of J stratified points over the texel's cell
    gt_frame: F64  # (T, 3, 3) rows tangent, bitangent, normal of the ground truth there
    frame: F64  # (T, 3, 3) the level's own frame (world → local)
    distance: F64  # (T,) texel centre to the true surface, m
    region: NDArray[np.int64] | None  # (T,) material region, if the ground truth has them


def texel_truth(gt: Any, geom: Geometry, cell: int = 2) -> TexelTruth:
    """Ground truth at every texel: at its centre, and at ``cell``² stratified points of its
    square (side √area, in its tangent plane), each taken to the closest true surface point.
    A texel as large as a pixel's footprint measures the BRDF averaged over that square, so
    that average is what its material can be compared with (``true_brdf(average=True)``)."""
    tx = geom.texels
    pos = tx.position.astype(np.float64)
    fr = gt.closest(pos)
    gt_frame = np.stack([fr["tangent"], fr["bitangent"], fr["normal"]], axis=1)
    side = np.sqrt(np.maximum(tx.area.astype(np.float64), 0.0))
    offs = (np.arange(cell) + 0.5) / cell - 0.5
    pts = [pos + side[:, None] * (a * tx.tangent + b * tx.bitangent)
           for a in offs for b in offs]
    cell_uv = np.stack([gt.closest(p)["uv"] for p in pts], axis=1)
    region = None
    if hasattr(gt, "region_of_texel"):  # PBR ground truth: matte / glossy / metal
        region = np.asarray(gt.region_of_texel(fr["uv"]), dtype=np.int64)
    return TexelTruth(fr["uv"], cell_uv, gt_frame, tx.frames().astype(np.float64),
                      fr["distance"], region)


def to_truth_frame(tt: TexelTruth, texel: NDArray[np.int64], d: NDArray[np.floating]) -> F64:
    """Local directions of the level's frame → the ground truth's local frame."""
    world = np.einsum("nji,nj->ni", tt.frame[texel], np.asarray(d, dtype=np.float64))
    out = np.einsum("nij,nj->ni", tt.gt_frame[texel], world)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def true_brdf(gt: Any, tt: TexelTruth, texel: NDArray[np.int64], wi: NDArray[np.floating],
              wo: NDArray[np.floating], average: bool = False) -> F64:
    """The true BRDF (N, 3) at the level's (texel, ωi, ωo), 0 below the true horizon: at
    the texel centre, or (``average``) the mean over the texel's cell."""
    gi, go = to_truth_frame(tt, texel, wi), to_truth_frame(tt, texel, wo)
    if average:
        j = tt.cell_uv.shape[1]
        f = sum(np.asarray(gt.brdf(tt.cell_uv[texel, k], gi, go), dtype=np.float64)
                for k in range(j)) / j
    else:
        f = np.asarray(gt.brdf(tt.uv[texel], gi, go), dtype=np.float64)
    below = (gi[:, 2] <= 0) | (go[:, 2] <= 0)
    f[below] = 0.0
    return f


def exact_samples(gt: Any, tt: TexelTruth, s: Samples) -> Samples:
    """``s`` with the values replaced by the true BRDF · cos θi (the capacity oracle),
    averaged over each texel's cell like the BRDF metric's truth."""
    f = true_brdf(gt, tt, s.texel, s.wi, s.wo, average=True)
    cos_i = np.clip(s.wi[:, 2].astype(np.float64), 0.0, None)
    return replace(s, value=(f * cos_i[:, None]).astype(np.float32))


# ============================================================================ metrics


def brdf_error(pred: F64, true: F64, texel: NDArray[np.int64], n_texels: int,
               region: NDArray[np.int64] | None = None, min_rows: int = 3) -> dict[str, Any]:
    """Per-texel relative RMS over the texel's rows; median over texels (and regions)."""
    err2 = np.bincount(texel, weights=np.sum((pred - true) ** 2, axis=1), minlength=n_texels)
    ref2 = np.bincount(texel, weights=np.sum(true**2, axis=1), minlength=n_texels)
    rows = np.bincount(texel, minlength=n_texels)
    ok = (rows >= min_rows) & (ref2 > 0)
    rel = np.sqrt(err2[ok] / ref2[ok])
    out: dict[str, Any] = {"median": float(np.median(rel)) if rel.size else math.nan,
                           "p90": float(np.percentile(rel, 90)) if rel.size else math.nan,
                           "texels": int(ok.sum()),
                           "negative": float(np.mean(pred < 0)) if pred.size else 0.0}
    if region is not None and rel.size:
        reg = region[np.nonzero(ok)[0]]
        out["by_region"] = {int(r): float(np.median(rel[reg == r])) for r in np.unique(reg)}
    return out


def hemisphere_pairs(n: int, rng: np.random.Generator, max_theta_deg: float = 70.0) -> tuple[F64, F64]:
    """``n`` random (ωi, ωo) pairs, uniform in solid angle up to ``max_theta_deg``."""

    def dirs() -> F64:
        cmin = math.cos(math.radians(max_theta_deg))
        z = rng.uniform(cmin, 1.0, n)
        phi = rng.uniform(0.0, 2 * math.pi, n)
        r = np.sqrt(1.0 - z**2)
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)

    return dirs(), dirs()


def off_slice_error(gt: Any, tt: TexelTruth, predict_brdf: Predict, texels: NDArray[np.int64],
                    pairs: int = 16, seed: int = 0) -> dict[str, Any]:
    """BRDF error at random hemisphere pairs in the *true* frame (what a rig may not see)."""
    rng = np.random.default_rng(seed)
    texel = np.repeat(texels, pairs)
    gi, go = hemisphere_pairs(texel.size, rng)
    # true local → the level's local frame
    wi = np.einsum("nij,nj->ni", tt.frame[texel], np.einsum("nji,nj->ni", tt.gt_frame[texel], gi))
    wo = np.einsum("nij,nj->ni", tt.frame[texel], np.einsum("nji,nj->ni", tt.gt_frame[texel], go))
    true = np.asarray(gt.brdf(tt.uv[texel], gi, go), dtype=np.float64)
    ok = (wi[:, 2] > 0.05) & (wo[:, 2] > 0.05)
    pred = np.zeros_like(true)
    pred[ok] = predict_brdf(texel[ok], wi[ok], wo[ok])
    return brdf_error(pred[ok], true[ok], texel[ok], len(tt.uv), None if tt.region is None
                      else tt.region)


subpixel_rays = R.subpixel_rays
image_error = R.image_error


def relight(geom: Geometry, camera: dict[str, Any], light_position: F64, intensity: F64,
            predict: Predict, exposure: float = 1.0, supersample: int = 3
            ) -> tuple[F64, NDArray[np.bool_]]:
    """Predicted image (H, W, 3) seen by ``camera`` under a point light and the mesh's hit
    mask (:func:`acquisition.relight.relight` on the level's surface)."""
    return R.relight(geom.surface, camera, light_position, intensity, predict, exposure,
                     supersample)


def _cast(geom: Geometry, o: F64, d: F64) -> tuple[Any, NDArray[np.bool_]]:
    return R.cast(geom.surface, o, d)


def _relight_rays(geom: Geometry, o: F64, d: F64, light_position: F64, intensity: F64,
                  predict: Predict) -> F64:
    """Radiance (N, 3) along rays ``o + t d`` (d unit) of the material on ``geom``."""
    return R.relight_rays(geom.surface, o, d, light_position, intensity, predict)


def relight_truth(gt: Any, view: str, light_position: F64, intensity: F64,
                  supersample: int = 3) -> F64:
    """The oracle through the relighting path: true mesh, true BRDF at each ray's hit
    (``supersample²`` rays per pixel, as :func:`relight`)."""
    cam = gt.cameras[view]
    pose = np.asarray(cam["cam_from_world"], dtype=np.float64)
    w, h = int(cam["width"]), int(cam["height"])
    img = np.zeros((h * w, 3))
    bundles = subpixel_rays(np.asarray(cam["K"]), pose, w, h, cam.get("distortion"), supersample)
    for o, d in bundles:
        ans = gt.scene().cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        hit = np.isfinite(ans["t_hit"].numpy())
        surf = gt.surface(ans["primitive_ids"].numpy()[hit], ans["primitive_uvs"].numpy()[hit])
        p = surf["point"]
        to_l = light_position[None, :] - p
        d2 = np.sum(to_l**2, axis=1)
        wi = gt.to_local(surf, to_l / np.sqrt(d2)[:, None])
        wo = gt.to_local(surf, -d[hit])
        lit = ~gt.occluded(p, surf["face_normal"], light_position)
        ok = (wi[:, 2] > 0) & (wo[:, 2] > 0) & lit
        val = np.zeros((p.shape[0], 3))
        if ok.any():
            f = np.asarray(gt.brdf(surf["uv"][ok], wi[ok], wo[ok]), dtype=np.float64)
            val[ok] = f * wi[ok, 2:3]
        img[hit] += val * intensity[None, :] / d2[:, None]
    return (img / len(bundles)).reshape(h, w, 3)


@dataclass(frozen=True)
class HeldOut:
    """An image the fit never saw: its file, camera (the true one) and light."""

    file: Path
    view: str
    light_position: F64
    intensity: F64
    exposure_s: float = 1.0


def heldout_images(gt: Any, store: SampleStore, capture: ResolvedCapture,
                   manifest: Path) -> list[HeldOut]:
    """The ground truth's own held-out images (``ground_truth/heldout.json``: not in the
    manifest, rendered with more samples) if it has them, else the store's held-out
    images."""
    listing = manifest.parent / "ground_truth" / "heldout.json"
    if listing.is_file():
        import json

        return [HeldOut(manifest.parent / e["file"], e["view"],
                        np.asarray(e["light_position"], dtype=np.float64),
                        np.asarray(e["intensity"], dtype=np.float64),
                        float(e.get("exposure_s", 1.0)))
                for e in json.loads(listing.read_text())["images"]]
    by_index = {im.index: im for im in capture.images}
    out = []
    for i in store.holdout_images:
        im = by_index.get(i)
        lpos = None if im is None else gt.light_position(im.view, im.light) if hasattr(
            gt, "light_position") else capture.light_position(im)
        if im is not None and lpos is not None:
            out.append(HeldOut(manifest.parent / im.file, im.view, np.asarray(lpos),
                               capture.lights[im.light].intensity, im.exposure_s))
    return out


def relight_errors(gt: Any, geom: Geometry, images: Sequence[HeldOut],
                   predict: Predict | None) -> dict[str, Any]:
    """Errors of held-out ``images`` relit with ``predict`` on ``geom`` (None: the oracle
    with the true mesh and BRDF) against the photographs, over the object's pixels; every
    image is seen through its true camera."""
    per = []
    for im in images:
        photo = read_image(im.file).astype(np.float64) / im.exposure_s
        mask = np.asarray(gt.cast(im.view)["hit"])
        if predict is None:
            pred = relight_truth(gt, im.view, im.light_position, im.intensity)
        else:
            pred, _ = relight(geom, gt.cameras[im.view], im.light_position, im.intensity,
                              predict)
        e = image_error(pred, photo, mask)
        e.update({"file": im.file.name, "view": im.view})
        per.append(e)
    rr = np.array([e["rel_rms"] for e in per])
    l1 = np.array([e["rel_l1"] for e in per])
    return {"rel_rms": float(np.median(rr)) if rr.size else math.nan,
            "rel_rms_p90": float(np.percentile(rr, 90)) if rr.size else math.nan,
            "rel_l1": float(np.median(l1)) if l1.size else math.nan,
            "images": per}


# ============================================================================ one level


@dataclass
class LevelResult:
    name: str
    brdf: dict[str, Any]
    relight: dict[str, Any]
    off_slice: dict[str, Any] | None
    samples_per_texel: float
    fit: dict[str, Any]

    def row(self) -> dict[str, Any]:
        out = {"level": self.name, "brdf_median": self.brdf["median"],
               "relight_rel_rms": self.relight["rel_rms"],
               "relight_rel_rms_p90": self.relight["rel_rms_p90"],
               "negative": self.brdf["negative"], "samples_per_texel": self.samples_per_texel,
               "surface_median": self.fit["surface_median"],
               "normal_deg_median": self.fit["normal_deg_median"]}
        if "by_region" in self.brdf:
            out["by_region"] = self.brdf["by_region"]
        if self.off_slice is not None:
            out["off_slice_median"] = self.off_slice["median"]
            out["off_slice_negative"] = self.off_slice["negative"]
        return out


FitFn = Callable[[Samples, int], Any]


def default_fit(params: dict[str, Any] | None = None) -> FitFn:
    """The ``fit`` job's SSF with its defaults (``fitting.registry.SSF_DEFAULTS``)."""
    from fitting import registry

    def fit(train: Samples, n_texels: int) -> Any:
        return registry.make_model("ssf", params or {}).fit(train, n_texels=n_texels)

    return fit


def evaluate_level(name: str, gt: Any, geom: Geometry, store: SampleStore, manifest: Path,
                   fit: FitFn, *, exact: bool = False, off_slice: bool = False,
                   max_heldout_images: int = 12, max_texels: int = 3000) -> LevelResult:
    """Fit on the store's training rows (``exact``: with true values) and measure."""
    tt = texel_truth(gt, geom)
    train, _ = store.read_all(holdout=False)
    train = train.take(train.weight > 0)
    allrows, _ = store.read_all(holdout=None)
    allrows = allrows.take(allrows.weight > 0)
    if exact:
        train = exact_samples(gt, tt, train)
    model = fit(train, store.n_texels)
    # BRDF error on up to ``max_texels`` texels (seeded), against the cell-averaged truth
    seen = np.unique(allrows.texel)
    rng = np.random.default_rng(0)
    pick = np.sort(rng.choice(seen, size=min(max_texels, seen.size), replace=False))
    rows = allrows.take(np.isin(allrows.texel, pick))
    pred = np.asarray(model.predict_brdf(rows.texel, rows.wi, rows.wo), dtype=np.float64)
    true = true_brdf(gt, tt, rows.texel, rows.wi, rows.wo, average=True)
    berr = brdf_error(pred, true, rows.texel, store.n_texels, tt.region)
    images = heldout_images(gt, store, geom.capture, manifest)[:max_heldout_images]
    rel = relight_errors(gt, geom, images, model.predict)
    off = None
    if off_slice:
        off = off_slice_error(gt, tt, model.predict_brdf, pick)
    spt = float(len(train) / max(np.unique(train.texel).size, 1))
    cos_n = np.clip(np.sum(tt.frame[:, 2] * tt.gt_frame[:, 2], axis=1), -1.0, 1.0)
    info = {"n_train": len(train), "n_texels": store.n_texels,
            "n_iter": getattr(model, "n_iter_", None),
            "surface_median": float(np.median(tt.distance)) / geom.size,
            "surface_p90": float(np.percentile(tt.distance, 90)) / geom.size,
            "normal_deg_median": float(np.degrees(np.median(np.arccos(cos_n))))}
    return LevelResult(name, berr, rel, off, spt, info)
