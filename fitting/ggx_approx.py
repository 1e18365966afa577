"""A glTF-compatible GGX lobe per texel fitted to another model's predictions.

glTF's metallic-roughness material is an isotropic GGX lobe with a Schlick Fresnel whose
F90 is 1, plus a Lambertian diffuse term: :class:`fitting.microfacet.Microfacet` with
``edge`` (F90) pinned to 1. Any model that predicts ``cos θi · ρ`` at (texel, ωi, ωo) (the
``predict`` of a model of the samples) is approximated by fitting that lobe to its own
predictions at a set of directions per texel:

* the capture's directions (the training samples' (texel, ωi, ωo)): where the source model
  was fitted, so where its predictions are data, not extrapolation; or
* :func:`fixed_pairs`, a fixed set of light × view directions on the hemisphere for every
  texel, where no sample directions are at hand.

The predictions are noise-free, so the microfacet fit runs without its noise guards
(``lobe_penalty = 0``: a texel keeps whatever lobe lowers the loss) and F90 is pulled to 1
with :data:`EDGE_WEIGHT` typical samples (glTF has no F90), which pins it to within
~1e-3 of 1 at a few hundred directions per texel. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fitting.metrics import rms
from fitting.microfacet import Microfacet
from fitting.samples import Samples

F64 = NDArray[np.float64]
Predict = Callable[[NDArray[np.int64], NDArray[Any], NDArray[Any]], ArrayLike]
#: F90 → 1 with the weight of this many typical samples of the Fresnel basis per texel
EDGE_WEIGHT = 1e4


def hemisphere(n: int, max_theta_deg: float = 80.0) -> F64:
    """``n`` unit directions spread evenly (a Fibonacci spiral, equal solid angle) over the
    upper hemisphere up to ``max_theta_deg`` from the normal (+z)."""
    i = np.arange(n, dtype=np.float64) + 0.5
    cos_max = math.cos(math.radians(max_theta_deg))
    z = 1.0 - i / n * (1.0 - cos_max)
    r = np.sqrt(np.maximum(1.0 - z * z, 0.0))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def fixed_pairs(n_texels: int, n_directions: int = 12
                ) -> tuple[NDArray[np.int64], F64, F64]:
    """(texel, wi, wo): every texel at every pair of ``n_directions`` light and view
    directions (:func:`hemisphere`), ``n_texels · n_directions²`` rows."""
    d = hemisphere(n_directions)
    wi = np.repeat(d, n_directions, axis=0)
    wo = np.tile(d, (n_directions, 1))
    m = wi.shape[0]
    texel = np.repeat(np.arange(n_texels, dtype=np.int64), m)
    return texel, np.tile(wi, (n_texels, 1)), np.tile(wo, (n_texels, 1))


def fit_ggx(predict: Predict, n_texels: int, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike,
            *, roughness_range: tuple[float, float] = (0.1, 1.0)) -> tuple[Microfacet, float]:
    """A GGX lobe per texel (F90 = 1) fitted to ``predict`` at (texel, wi, wo); returns the
    lobe and its relative RMS against the predictions it was fitted to (how far the
    source model is from any such lobe at those directions).

    Negative or non-finite predictions (a residual dipping below zero) are fitted as 0:
    a BRDF is ≥ 0, and the lobe's fit is a non-negative least squares anyway."""
    t = np.ascontiguousarray(texel, dtype=np.int64).reshape(-1)
    wi_ = np.asarray(wi, dtype=np.float64).reshape(-1, 3)
    wo_ = np.asarray(wo, dtype=np.float64).reshape(-1, 3)
    value = np.asarray(predict(t, wi_, wo_), dtype=np.float64).reshape(-1, 3)
    value = np.where(np.isfinite(value), np.maximum(value, 0.0), 0.0)
    lobe = Microfacet(lobe_penalty=0.0, edge_weight=EDGE_WEIGHT, max_reflectance=1.0,
                      roughness_range=roughness_range, residual_components=0)
    lobe.fit(Samples.from_arrays(t, wi_, wo_, value), n_texels=n_texels)
    approx = lobe.predict(t, wi_, wo_)
    scale = float(np.sqrt(np.mean(value**2)))
    return lobe, (rms(approx, value) / scale if scale > 0 else 0.0)
