"""Registration options: the ``register`` job's params record, checked at commit.

A :class:`~acquisition.params.StageParams` model: the commit body's ``register`` field, the
OpenAPI schema and what the job builds with :meth:`RegistrationOptions.from_params` are
this one class.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, Self

from pydantic import Field, model_validator

from acquisition.params import StageParams
from acquisition.registration.errors import RegistrationError

GeometryMode = Literal["auto", "scan", "hull", "poisson", "plane"]
MaskMode = Literal["auto", "threshold", "files"]
MatchingMode = Literal["auto", "exhaustive", "sequential", "spatial"]
AtlasMethod = Literal["charts", "uvatlas"]

SEED_MAX = 2**31 - 1  # COLMAP's and Open3D's seeds are C ints


class RegistrationOptions(StageParams):
    """Parameters of the ``register`` job (all optional; defaults suit a 24–60 view dome)."""

    label = "registration parameter"

    atlas_resolution: int = Field(0, ge=0, le=16384, description=(
        "Texel-map (UV atlas) resolution: the atlas image is `atlas_resolution` squared "
        "(at least 16); 0 (the default) derives it from the capture: texels "
        "`texel_footprint` pixel footprints on the surface wide."))
    texel_footprint: float = Field(0.0, ge=0, le=16.0, description=(
        "Automatic atlas: the texel side in pixel footprints (2 = texels of 2×2 pixels; at "
        "least 0.25). 0 (the default) chooses it from the capture: the smallest side, at "
        "least one footprint, that gives a texel `target_observations_per_texel` pixel "
        "observations (samples per texel × pixels per sample)."))
    target_observations_per_texel: float = Field(144.0, gt=0, le=1e6, description=(
        "Automatic texel size: the pixel observations a texel should get, i.e. the images "
        "that see a surface point lit (median over the surface, set by the rig: one sample "
        "per image and texel, whatever its size) times the pixels each sample averages "
        "(the texel's area in pixel footprints). Measured on the tiny synthetic dome: 144 "
        "(texels of 4×4 footprints there) fits and generalises better than texels one "
        "pixel wide at a sixteenth of the samples."))
    atlas_method: AtlasMethod = Field("charts", description=(
        "UV atlas: `charts` (deterministic: normal-cone charts projected onto their plane, "
        "one texel density, shelf-packed) or `uvatlas` (Open3D's UVAtlas: less stretch and "
        "a denser packing, but other charts and texel counts on every run)."))
    atlas_partitions: int = Field(4, ge=1, description=(
        "`uvatlas`: Open3D `compute_uvatlas` partitions (4 or more: one partition is 10–30× "
        "slower)."))
    atlas_gutter: float = Field(2.0, ge=0, description="Gutter between UV charts, in atlas pixels.")
    target_triangles: int = Field(20000, ge=100, description=(
        "Simplify the mesh to at most this many triangles."))
    geometry: GeometryMode = Field("auto", description=(
        "`auto`: the uploaded scan if any, a plane for planar rigs, else the visual hull; "
        "`poisson`: Poisson surface from the SfM points (trimmed)."))
    hull_resolution: int = Field(96, ge=16, le=512, description=(
        "Visual hull grid cells along the longest side of the object's box (fine level)."))
    masks: MaskMode = Field("auto", description=(
        "Object masks: `threshold` of the dark background, or supplied mask `files` (role "
        "`mask`, named after the view id); `auto` uses files when the capture has them."))
    mask_threshold: float = Field(0.002, gt=0, lt=1, description=(
        "Mask threshold, as a fraction of the registration image's 99.5th-percentile "
        "luminance (which sits on highlights, so dark and grazing parts need a low one); "
        "never below twice the noise of the dark background at the image border."))
    hull_outvoted: int = Field(1, ge=0, le=3, description=(
        "Views whose silhouette may miss a part of the object without carving it from the hull."))
    mvs: bool = Field(True, description=(
        "Multi-view stereo inside the visual hull (plane sweep, NCC), fused with the hull."))
    mvs_min_ncc: float = Field(0.6, gt=-1, lt=1, description="Mean NCC an MVS depth needs to count.")
    mvs_stride: int = Field(0, ge=0, description=(
        "MVS rays: every `mvs_stride`-th pixel (0: about 64 rays across the image)."))
    mvs_slanted: bool = Field(True, description=(
        "MVS also tries the plane of the hull's normal (oblique surfaces near the rims): "
        "~6 % more stereo points for ~40 % more sweep time."))
    poisson_depth: int = Field(8, ge=4, le=12, description="Poisson octree depth.")
    poisson_density_quantile: float = Field(0.05, ge=0, lt=1, description=(
        "Quantile of the Poisson vertex densities trimmed away."))
    refine_intrinsics: bool = Field(False, description=(
        "Refine intrinsics (focal, principal point, distortion) with poses held fixed."))
    triangulate_known: bool = Field(True, description=(
        "Triangulate SfM points when the poses are known (report, alignment, hull refinement)."))
    max_exhaustive_views: int = Field(60, ge=2, description=(
        "Exhaustive matching up to this many views, then `sequential`/`spatial` pairing."))
    matching: MatchingMode = Field("auto", description="Feature-matching strategy.")
    sequential_overlap: int = Field(12, ge=1, description=(
        "Sequential matching: each view is matched with this many following views."))
    max_features: int = Field(8192, ge=64, description="SIFT: at most this many keypoints per image.")
    max_image_size: int = Field(3200, ge=64, description=(
        "SIFT: images are downscaled to at most this many pixels on their longer side."))
    sift_affine: bool = Field(False, description=(
        "Affine-covariant SIFT with domain-size pooling (slower, more accurate matches)."))
    seed: int = Field(0, ge=0, le=SEED_MAX, description=(
        "Base random seed of SfM; retry `k` uses `seed + k` and relaxed settings."))
    retries: int = Field(2, ge=0, le=10, description="SfM retries with relaxed settings.")
    threads: int = Field(1, ge=1, le=1024, description=(
        "Threads for pycolmap and Open3D (1 = deterministic; the job's default is the "
        "service's `MATACQ_COLMAP_THREADS`)."))
    min_views: int = Field(4, ge=2, description="Fewer views than this fails before SfM runs.")
    min_registered_fraction: float = Field(0.8, ge=0, le=1, description=(
        "SfM validation: the fraction of views that must register."))
    max_reprojection_error_px: float = Field(2.0, gt=0, description=(
        "SfM validation: the largest mean reprojection error, in pixels."))
    max_centre_error: float = Field(0.03, gt=0, description=(
        "SfM validation: the largest camera-centre disagreement with the manifest, as a "
        "fraction of the mean camera distance to the object."))
    min_features: int = Field(150, ge=0, description=(
        "Median SIFT keypoints per registration image below which the object is "
        "\"weakly textured\"."))
    support_radius: float = Field(0.03, gt=0, description=(
        "Distance (fraction of object size) within which a surface point counts as "
        "supported by an SfM point."))

    @model_validator(mode="after")
    def _seeds_fit(self) -> Self:
        if self.seed + self.retries > SEED_MAX:
            raise ValueError(f"seed + retries must be at most {SEED_MAX}")
        if 0 < self.atlas_resolution < 16:
            raise ValueError("atlas_resolution must be 0 (automatic) or at least 16")
        if 0 < self.texel_footprint < 0.25:
            raise ValueError("texel_footprint must be 0 (automatic) or at least 0.25")
        return self

    @classmethod
    def from_params(cls, params: Mapping[str, Any] | None) -> Self:
        """Build from a job's params dict; unknown keys or wrong values raise
        :class:`RegistrationError` (reason ``bad_params``) naming each."""
        try:
            return super().from_params(params)
        except ValueError as exc:
            raise RegistrationError(str(exc), reason="bad_params", stage="options") from None

    def check(self) -> None:
        """Raise :class:`RegistrationError` if the options are invalid. A record built by
        ``RegistrationOptions(...)`` or :meth:`from_params` is valid by construction; this
        re-checks one built otherwise (``model_construct``, ``model_copy(update=...)``)."""
        type(self).from_params(self.model_dump())
