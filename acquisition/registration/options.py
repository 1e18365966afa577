"""Registration options: a dataclass that is also the ``register`` job's params record."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, fields
from typing import Any, Literal

from acquisition.registration.errors import RegistrationError

GeometryMode = Literal["auto", "scan", "hull", "poisson", "plane"]
MaskMode = Literal["auto", "threshold", "files"]
MatchingMode = Literal["auto", "exhaustive", "sequential", "spatial"]


@dataclass(frozen=True)
class RegistrationOptions:
    """Parameters of the ``register`` job (all optional; defaults suit a 24–60 view dome)."""

    #: Texel-map (UV atlas) resolution: the atlas image is ``atlas_resolution`` squared;
    #: 0 (the default) derives it from the capture: texels as large as one pixel's
    #: footprint on the surface (``texel_size.texel_budget``), times ``texel_footprint``.
    atlas_resolution: int = 0
    #: Automatic atlas: texel side in pixel footprints (2 = texels of 2×2 pixels).
    texel_footprint: float = 1.0
    #: Open3D ``compute_uvatlas`` partitions (≥ 4; one partition is 10–30× slower).
    atlas_partitions: int = 4
    #: Gutter between UV charts, in atlas pixels.
    atlas_gutter: float = 2.0
    #: Simplify the mesh to at most this many triangles.
    target_triangles: int = 20000
    #: ``auto``: uploaded scan if any, plane for planar rigs, else visual hull;
    #: ``poisson``: Poisson surface from the SfM points (trimmed).
    geometry: GeometryMode = "auto"
    #: Visual hull grid cells along the longest side of the object's box (fine level).
    hull_resolution: int = 96
    #: Object masks: threshold of the dark background, or supplied mask files (role ``mask``,
    #: named after the view id); ``auto`` uses files when the capture has them.
    masks: MaskMode = "auto"
    #: Mask threshold, as a fraction of the registration image's 99.5th-percentile luminance
    #: (which sits on highlights, so dark and grazing parts need a low one); never below
    #: twice the noise of the dark background at the image border.
    mask_threshold: float = 0.002
    #: Views whose silhouette may miss a part of the object without carving it from the hull.
    hull_outvoted: int = 1
    #: Multi-view stereo inside the visual hull (plane sweep, NCC), fused with the hull.
    mvs: bool = True
    #: Mean NCC an MVS depth needs to count.
    mvs_min_ncc: float = 0.6
    #: MVS rays: every ``mvs_stride``-th pixel (0: about 64 rays across the image).
    mvs_stride: int = 0
    #: MVS also tries the plane of the hull's normal (oblique surfaces near the rims):
    #: ~6 % more stereo points for ~40 % more sweep time.
    mvs_slanted: bool = True
    #: Poisson octree depth and the density quantile trimmed away.
    poisson_depth: int = 8
    poisson_density_quantile: float = 0.05
    #: Refine intrinsics (focal, principal point, distortion) with poses held fixed.
    refine_intrinsics: bool = False
    #: Triangulate SfM points when the poses are known (report, alignment, hull refinement).
    triangulate_known: bool = True
    #: Exhaustive matching up to this many views, then ``sequential``/``spatial`` pairing.
    max_exhaustive_views: int = 60
    matching: MatchingMode = "auto"
    sequential_overlap: int = 12
    #: SIFT: at most this many keypoints per image, on images at most this large (px).
    max_features: int = 8192
    max_image_size: int = 3200
    #: Affine-covariant SIFT with domain-size pooling (slower, more accurate matches).
    sift_affine: bool = False
    #: Base random seed of SfM; retry ``k`` uses ``seed + k`` and relaxed settings.
    seed: int = 0
    retries: int = 2
    #: Threads for pycolmap and Open3D (1 = deterministic).
    threads: int = 1
    #: Fewer views than this fails before SfM runs.
    min_views: int = 4
    #: SfM validation: registered fraction, mean reprojection error, camera-centre agreement
    #: with the manifest (fraction of the mean camera distance to the object).
    min_registered_fraction: float = 0.8
    max_reprojection_error_px: float = 2.0
    max_centre_error: float = 0.03
    #: Median SIFT keypoints per registration image below which the object is "weakly textured".
    min_features: int = 150
    #: Distance (fraction of object size) within which a surface point counts as supported
    #: by an SfM point.
    support_radius: float = 0.03

    @classmethod
    def from_params(cls, params: dict[str, Any] | None) -> RegistrationOptions:
        """Build from a job's params dict; unknown keys or wrong types raise
        :class:`RegistrationError` (reason ``bad_params``)."""
        params = dict(params or {})
        known = {f.name: f for f in fields(cls)}
        unknown = sorted(set(params) - set(known))
        if unknown:
            raise RegistrationError(
                f"unknown registration parameter(s) {unknown}; known: {sorted(known)}",
                reason="bad_params", stage="options")
        hints = typing.get_type_hints(cls)
        out: dict[str, Any] = {}
        for name, value in params.items():
            out[name] = _coerce(name, hints[name], value)
        opts = cls(**out)
        opts.check()
        return opts

    def to_params(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def check(self) -> None:
        bad = []
        if self.atlas_resolution != 0 and not 16 <= self.atlas_resolution <= 16384:
            bad.append("atlas_resolution must be 0 (automatic) or in [16, 16384]")
        if not 0.25 <= self.texel_footprint <= 16.0:
            bad.append("texel_footprint must be in [0.25, 16]")
        if self.atlas_partitions < 1:
            bad.append("atlas_partitions must be ≥ 1")
        if self.target_triangles < 100:
            bad.append("target_triangles must be ≥ 100")
        if not 16 <= self.hull_resolution <= 512:
            bad.append("hull_resolution must be in [16, 512]")
        if not 0.0 < self.mask_threshold < 1.0:
            bad.append("mask_threshold must be in (0, 1)")
        if not 0.0 <= self.min_registered_fraction <= 1.0:
            bad.append("min_registered_fraction must be in [0, 1]")
        if self.threads < 1:
            bad.append("threads must be ≥ 1")
        if self.retries < 0:
            bad.append("retries must be ≥ 0")
        if self.min_views < 2:
            bad.append("min_views must be ≥ 2")
        if not 4 <= self.poisson_depth <= 12:
            bad.append("poisson_depth must be in [4, 12]")
        if not 0 <= self.hull_outvoted <= 3:
            bad.append("hull_outvoted must be in [0, 3]")
        if not -1.0 < self.mvs_min_ncc < 1.0:
            bad.append("mvs_min_ncc must be in (-1, 1)")
        if self.mvs_stride < 0:
            bad.append("mvs_stride must be ≥ 0")
        if bad:
            raise RegistrationError("invalid registration parameters: " + "; ".join(bad),
                                    reason="bad_params", stage="options")


def _coerce(name: str, hint: Any, value: Any) -> Any:
    origin = typing.get_origin(hint)
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise RegistrationError(f"parameter {name!r} must be one of {list(allowed)}, "
                                    f"got {value!r}", reason="bad_params", stage="options")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise RegistrationError(f"parameter {name!r} must be true or false, got {value!r}",
                                    reason="bad_params", stage="options")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RegistrationError(f"parameter {name!r} must be an integer, got {value!r}",
                                    reason="bad_params", stage="options")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise RegistrationError(f"parameter {name!r} must be a number, got {value!r}",
                                    reason="bad_params", stage="options")
        return float(value)
    return value
