"""Options of the ``extract`` job (:class:`ExtractOptions`), apart from the extraction itself
so that the service checks them at commit without loading Open3D and the numba kernels.
``acquisition.extract`` re-exports them."""

from __future__ import annotations

from typing import Literal, Self

from pydantic import Field, model_validator

from acquisition.params import StageParams

FootprintMode = Literal["auto", "bilinear"]
HdrMethod = Literal["auto", "response_curve", "debevec"]
Prefer = Literal["exr", "ldr", "all"]


class ExtractOptions(StageParams):
    """Parameters of the ``extract`` job (build from a params dict with :meth:`from_params`;
    the commit body's ``extract`` field and its OpenAPI schema are this class)."""

    label = "extract option"

    batch_images: int = Field(8, ge=1, description="Shots per batch (per sorted run of the store).")
    saturation: float = Field(0.98, gt=0, le=1, description=(
        "LDR: codes ≥ saturation·(2^bits − 1) are saturated."))
    underexposure: float = Field(0.005, ge=0, lt=1, description=(
        "LDR: codes ≤ underexposure·(2^bits − 1) are underexposed (below `saturation`)."))
    exr_saturation: float | None = Field(None, description=(
        "Linear images: values ≥ this are saturated (none: no limit)."))
    exr_floor: float | None = Field(None, description=(
        "Linear images: values ≤ this are underexposed (none: no floor)."))
    min_cos: float = Field(0.05, ge=0, lt=1, description="cos θi or cos θo below this → weight 0.")
    footprint: FootprintMode = Field("auto", description=(
        "`auto`: the mean of the pixels inside a texel where it covers whole pixels; "
        "`bilinear`: its centre only."))
    footprint_min_pixels: int = Field(1, ge=1, description=(
        "Texels with fewer footprint pixels are read bilinearly."))
    holdout_fraction: float = Field(0.1, ge=0, lt=1, description=(
        "Fraction of shots (whole images) held out for validation."))
    seed: int = Field(0, ge=0, le=2**32 - 1, description="Seeds the held-out split.")
    dense: bool | None = Field(None, description=(
        "Write the dense tensor (none: where the rig allows it)."))
    chunk_texels: int = Field(65536, ge=1, description="Texels per store chunk (at most).")
    chunk_samples: int = Field(1 << 21, ge=1, description=(
        "Samples per store chunk (at most, unless one texel has more)."))
    visibility_eps: float = Field(1e-3, ge=0, lt=0.5, description=(
        "Relative: a hit before t = 1 − eps occludes the texel."))
    shadow_offset: float | None = Field(None, ge=0, description=(
        "Shadow rays start this far (m) along the normal (none: 1e-4 × the mesh's "
        "bounding-box diagonal)."))
    hdr: HdrMethod = Field("auto", description=(
        "LDR brackets to HDR: `auto` follows the manifest's encoding and response curve."))
    prefer: Prefer = Field("exr", description=(
        "A (view, light) shot both as EXR and LDR: which to use."))
    vignetting: dict[str, str] | None = Field(None, description=(
        "Sensor id → capture file of its vignetting gain map."))
    mixed_pixel_check: bool = Field(True, description=(
        "Mask samples whose bilinear taps see another surface or the background."))
    keep_masked: bool = Field(True, description="Keep weight-0 rows (false: drop them).")
    light_cache: int = Field(64, ge=1, description="Shadow masks cached (light positions).")

    @model_validator(mode="after")
    def _underexposure_below_saturation(self) -> Self:
        if self.underexposure >= self.saturation:
            raise ValueError(f"'underexposure' ({self.underexposure}) must be below "
                             f"'saturation' ({self.saturation})")
        return self
