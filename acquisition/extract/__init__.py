"""Sample extraction: registered images → per-texel irregular reflectance samples.

For every image (an EXR, or an LDR bracket merged to HDR: a *shot*) and every texel of a
:class:`~acquisition.texels.TexelMap`, vectorised over texels per image:

1. **Projection.** The texel centre goes into the camera frame with ``cam_from_world``
   (3×4, world → camera, COLMAP/OpenCV axes: x right, y down, z forward) and through the
   sensor's lens model (:class:`~acquisition.camera.Camera`, ``cv2.projectPoints``) to
   *index* coordinates, in which the centre of pixel (row r, column c) is (c, r). A texel is a candidate when it projects
   inside [0, W−1] × [0, H−1] (both bilinear taps inside), lies in front of the camera,
   and faces it (shading normal · direction to camera > 0).
2. **Visibility.** A ray camera → texel centre is cast into the mesh (Open3D
   ``RaycastingScene.test_occlusions``, direction = texel − camera, so the texel is at
   t = 1): any hit before ``1 − visibility_eps`` occludes it (a relative epsilon).
3. **Cast shadow.** A ray from the texel centre offset by ``shadow_offset`` along the
   normal to the light; any hit before the light shadows it. Texels whose normal faces
   away from the light are unlit without a ray.
4. **Directions.** ``wi`` (to the light) and ``wo`` (to the camera) in the texel's local
   frame: rows tangent (+x), bitangent (+y), normal (+z) of :meth:`TexelMap.frames`.
5. **Pixel.** Bilinear interpolation at the projected centre; where a texel covers whole
   pixels (``footprint="auto"``), the mean of its *footprint*: the pixels whose rays (cast
   once per view into a depth map) hit the surface inside the texel's cell, i.e. closer
   to its centre than to any other texel's (3D nearest neighbour, within one texel side).
   At chart seams this follows the surface, not the atlas.
6. **Radiometry.** ``value = L · d² / I`` with L the pixel's radiance per second of
   exposure (``pixel / exposure_s``, divided by an optional per-sensor vignetting map),
   d the texel–light distance and I the light's RGB intensity: BRDF · cos θi.
7. **Masks and weight.** A sample whose pixels are saturated, underexposed, NaN/Inf, or
   *mixed* (a bilinear tap whose ray hits a different surface or the background, judged
   against a per-view depth map and the texel's tangent plane: silhouettes and occlusion
   edges) keeps its row with weight 0, as does one with cos θi or cos θo below
   ``min_cos``. Otherwise ``weight = cos θo · confidence`` (foreshortening: fewer pixels
   per texel at grazing views; the HDR merge's confidence in [0, 1]).

Visibility, the per-view depth map and the footprint are computed once per view, the
shadow test once per light position (both cached), so a dome with V views × L lights
costs V visibility passes and L shadow passes. Shots stream in batches into the
:class:`~acquisition.samples_store.SampleStoreWriter`; memory does not grow with their
number. Bad data (an unreadable image, NaNs, an all-saturated image) yields masked samples
and a warning in the report, never an exception.

Execution: the per-element steps (front/facing test, ray bundles, ``wo``, mixed-pixel
test, atlas step, footprint grouping, pixel gathers and radiometry, dense directions) are
fused numba kernels (``cache=True``: compiled once, a few seconds, then loaded from
``__pycache__``); the nearest texel of each depth-map hit comes from Open3D's
nearest-neighbour index (the ``k`` nearest from a ``cKDTree`` only for the ~2 % of hits
outside their nearest texel's cell); the depth map is cast only over the box around the
visible texels' projections. Images are decoded one shot ahead on a worker thread.

Modules, in the order of the steps: :mod:`.shots` (shots and the held-out split),
:mod:`.visibility` (steps 1–3 and the reads of 5: per-view geometry, depth map, footprint,
atlas cells, shadow cache), :mod:`.images` (HDR reading, vignetting), :mod:`.radiometry`
(steps 4–7 for one shot), :mod:`.kernels` (the numba loops), :mod:`.dense` (the dense
tensor), :mod:`.report` and :mod:`.driver` (:func:`extract`, :func:`with_cameras`). The
options are :class:`~acquisition.extract_options.ExtractOptions` (apart, so that the service
checks them without loading this package); the lens is :class:`acquisition.camera.Camera`.
"""

from __future__ import annotations

from acquisition.extract.driver import extract, with_cameras
from acquisition.extract.images import ImageSource
from acquisition.extract.report import ExtractReport, ShotOutcome
from acquisition.extract.shots import Shot, group_shots, holdout_split
from acquisition.extract_options import ExtractOptions, Prefer

__all__ = ["ExtractOptions", "ExtractReport", "ImageSource", "Prefer", "Shot", "ShotOutcome",
           "extract", "group_shots", "holdout_split", "with_cameras"]
