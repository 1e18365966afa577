"""A microfacet lobe per texel, optionally with an SSF fitted to its residual.

Model, per texel ``t`` and channel ``k``, in the local frame (n = +z, ``wi``
towards the light, ``wo`` towards the camera, ``h = normalize(wi + wo)``)::

    ρ_k = a_k / π + D(h; α) G2(wi, wo; α) / (4 cos θi cos θo) · (b_k (1 − s) + c_k s)
    s   = (1 − wi·h)^5                                   (Schlick)

``D`` is the isotropic GGX (Trowbridge–Reitz) distribution
``α² / (π (cos²θh (α² − 1) + 1)²)`` and ``G2`` the height-correlated Smith
masking-shadowing ``1 / (1 + Λ(wi) + Λ(wo))`` with
``Λ(w) = (√(1 + α² tan²θ) − 1) / 2``: the same lobe as the ``plastic`` and
``brushed_metal`` materials of ``acquisition.synthetic`` (isotropic here).
So ``a`` is the diffuse albedo, ``b`` the Schlick F0 and ``c`` the Schlick
F90 ("edge"; 1 for a physical Schlick Fresnel, left free here).

Roughness convention: ``roughness_`` is the perceptual roughness ``r`` of
glTF's metallic-roughness model and Disney's BRDF; the GGX width is
``α = r²`` (``alpha_``). ``roughness_range`` and the grid are in ``r``.
The value fitted is ``cos θi · ρ`` (``Samples.value``); ρ is 0 where
``cos θi ≤ 0`` or ``cos θo ≤ 0``.

Fit
---
For a fixed α the value is linear in ``(a_k, b_k, c_k)``, so each texel and
channel is a 3-unknown weighted least-squares problem with ``a, b, c ≥ 0``.
One pass over the samples (a numba kernel) accumulates every texel's 3×3
normal matrix and its three right-hand sides for a per-texel α; the
non-negative solution is exact: the 7 non-empty active sets (and the empty
one) are solved in closed form, the feasible ones kept and the lowest
objective taken (the NNLS optimum is one of them). That enumeration runs per
texel in a second numba kernel (~2 ms for 20 000 texels; a vectorised numpy
version over all texels took twice as long as the accumulation pass itself).

α is searched per texel on a log grid of ``roughness_grid`` values of ``r``
(one pass per value, all texels at once), then refined (``refine``) by a
safeguarded parabolic search in ``ln α`` on the bracket of the best grid
point's neighbours (parabola vertex, golden-section step when the vertex is
unusable), one pass per step, at most ``max_iter`` steps, until every
bracket is narrower than ``tol`` in ``ln α``. (A vertex-distance stop and
Brent's minimum step were tried: both stop early or creep on these
objectives, whose curvature changes where the NNLS active set does.)

Cost (measured, 1e6 samples, 20 000 texels, one core): about 2 s of CPU for
the whole base fit — 24 grid passes of ~14 ms, 20 refinement passes; the
passes are serial and deterministic.

Prior (how poorly observed texels borrow)
-----------------------------------------
A first grid search runs without a prior. A texel *borrows* when its
effective sample count ``n_t = (Σw)² / Σw²`` is below ``min_samples``, when it
has no samples, or when its 3×3 normal matrix (scaled to a unit diagonal) is
numerically singular at its best α; the others are *well determined*. Each
borrowing texel's prior target ``(ā, b̄, c̄, ln ᾱ)`` is the per-parameter
median of the ``prior_neighbours`` well-determined texels nearest in
appearance — the log of the texel's Lambertian colour estimate
``Σ w cos θi v / Σ w cos² θi`` — (a texel with no samples takes the global
median; a look-alike whose lobe fails the lobe test below lends a Lambertian
one). Then the grid search runs again for the borrowing texels with the
penalty::

    λ_t [ Σ_k Σ_j M_tj(α) (θ_jk − θ̄_jk)² + E_t ((ln α − ln ᾱ) / L)² ],
    λ_t = prior_weight · Σw_t / n_t

``M_tj(α)`` is the texel's own mean squared basis function ``j`` per unit
weight with one globally typical sample mixed in (so parameters its samples
do not see still get a pull), ``E_t`` its mean ``Σ_k v_k²`` per unit weight
and ``L`` the width of the grid in ``ln α``: the prior is worth
``prior_weight`` typical samples, so relative to the data it weighs
``prior_weight / n_t``. (Applied to every texel, such a prior measurably
biased well-observed ones — a shallow (F0, α, a) valley moved to its bottom
for the cost of one sample — so well-determined texels get none.)
With no well-determined texel at all the prior is ``a`` = the Lambertian
estimate, ``b`` = 0.04, ``c`` = 1, ``r`` = 0.5.

F90
---
``s`` is small unless θd is large, so F90 is seen by grazing pairs only and
drifts (×260 off on 15 samples per texel). ``edge_weight > 0`` adds, on every
texel, ``edge_weight · (Σw_t/n_t) · M_2(α) · Σ_k (c_k − 1)²``: F90 pulled to the
physical 1 with the weight of that many typical samples. Measured on the
recovery data of the tests (F90 true in [0.85, 1]): at 80 samples per texel
it bounds the worst F90 error (1.36 → 0.20 at weight 1) but raises the median
held-out BRDF error (0.38 % → 0.50 %); at 15 per texel it lowers the held-out
value RMS (0.24 → 0.15). Default 0 (free), as the model is stated.

Lobe selection
--------------
With noise, a matte texel's best fit is often a very sharp lobe that catches
one noisy sample: invisible in training, a spike at held-out directions. So
a texel keeps its lobe only when it lowers the data loss more than a BIC
penalty: ``gain > lobe_penalty · 7 ln(3 n_t) σ̂²`` (7 more unknowns: α and
``b, c`` per channel; ``σ̂²`` the full model's loss per degree of freedom,
``3 n_t − 10``). Otherwise it becomes Lambertian (``b = c = 0``, ``a`` the
diffuse-only fit, roughness the top of the range); ``lobeless_`` marks them.
Borrowing texels are not tested (their prior decides).

Unseen peaks
------------
A texel's samples often miss its lobe's peak: few views and lights, and on a registered
mesh the normal is off, so the highlight lands between them. Its objective is then nearly
flat along a ridge of (α, F0): a sharp, tall lobe fits the tail as well as a wide, low one,
and the fit takes whichever the noise favours. A sharp one predicts, at a held-out pair
near the mirror direction, hundreds of times what the texel ever showed (the tiny
synthetic dome of ``test_pipeline``, registered: one texel predicted 126 where the photo
held 0.26, and ten texels made 99.96 % of the held-out error, SER 452). So a texel whose
lobe predicts, at the mirror direction of one of its own lights, more than
:data:`PEAK_RATIO` times the largest value it observed takes the roughest grid value whose
objective is within ``roughness_slack · σ̂²`` of its best (``σ̂²`` its loss per degree of
freedom, as the lobe test's): the widest lobe its samples cannot tell from the best.
Measured (held-out SER, default microfacet → with the rule): that dome 452 → 0.29, the
tiny dome of seed 1 0.35 → 0.28; the planar and coaxial captures unchanged (0.480, 0.282).

Normals
-------
The registered mesh's normals can be far off (Mitsuba dome, hull + MVS: 18.7° median on
the metal, 4–5° elsewhere), and a sharp lobe in a wrong frame is wrong everywhere. With
``refine_normals`` each texel that is well determined (not borrowing, ``n_eff ≥
min_samples``) gets its own normal ``n'`` (``normal_``, in its local frame), found after the
grid search by a pattern search on the texel's objective: a coarse pattern (rings at 1/3,
2/3 and all of ``normal_search_deg`` around +z: 30 normals, each scored at the texel's α
and at 2, ½ and ¼ times it), then compass steps of 1/6, 1/12, 1/24 and 1/48 of it (6
normals around the best so far, scored at α and α·e^±0.35, each step repeated while it
moves some texel, at most twice). A candidate's score is one accumulation pass and the
exact NNLS (the reflectance box only where the NNLS objective could still beat the texel's
best: the box optimum is no lower). A tilt is kept only where it beats the untilted lobe at
its refined α by more than its two unknowns are worth, by the BIC test of the lobes:
``gain > normal_penalty · 2 ln(3 n_t) σ̂²``. Then the prior, the α refinement and the rest
run with every sample in its texel's refined frame (:func:`normal_frames`: ``t'`` the local
x axis made orthogonal to ``n'``, ``b' = n' × t'``); ``predict`` takes directions in the
texel map's frames and turns them into the refined ones itself. The α refinement waits for
the search (its iterates are what a job's early stopping judges).

Measured (``bench/README.md``, "Refined normals"): on the Mitsuba captures' registered
geometry it helps — dome BRDF error 28.9 → 25.1 %, held-out relighting 94.1 → 88.5 %;
coaxial 33.5 → 29.7 % and 83.6 → 73.4 %; the dome metal's normals 18.7° → 6.6° — but on
true geometry it tilts normals that were right (dome relighting 32.9 → 35.9 %), and on the
project's own synthetic captures (registered, ≈ 8 samples a texel, the planar one
anisotropic) the held-out SER gets worse: dome 0.28 → 0.33, coaxial 0.28 → 0.34, planar
0.48 → 0.85 (tilts standing in for the anisotropy). Hence off by default; 3–5× the lobe
fit's time.

Residual
--------
``residual_components > 0`` fits ``fitting.ssf.SSF(components=...,
seed=seed, **residual_params)`` to ``value − base value`` after the base and
adds its prediction. The sum can be negative where the residual dips below
the lobe, so ``predict_brdf`` clamps it at 0 (and ``predict`` returns
``cos θi ·`` that clamped BRDF); without a residual both are ≥ 0 by
construction.
"""

from __future__ import annotations

import copy
import math
import numbers
import time
from collections.abc import Callable
from functools import partial
from typing import Any, ClassVar

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from fitting import metrics
from fitting.base import InvalidParams, NotFittedError, get_params, param_names
from fitting.boxqp import boxqp3
from fitting.samples import Samples
from fitting.ssf import SSF

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Callback = Callable[[int, dict[str, Any]], Any]

FORMAT = "matacq.microfacet"
FORMAT_VERSION = 2
#: the version a material without refined normals is written as (readable by v1 readers)
FORMAT_VERSION_PLAIN = 1
INV_PI = 1.0 / math.pi
GOLDEN = 0.3819660112501051
#: prior used when no texel is well determined: F0, F90, roughness
FALLBACK_F0 = 0.04
FALLBACK_F90 = 1.0
FALLBACK_ROUGHNESS = 0.5
#: geometry columns: cos θi, cos θo, cos² θh, tan² θi, tan² θo, Schlick s
_GEO = 6
#: packed symmetric 3×3: (i, j) → column of A
_SYM = ((0, 1, 2), (1, 3, 4), (2, 4, 5))


# ============================================================================ geometry


def _number(v: Any) -> bool:
    """A real number (bool is not one, though Python says it is an int)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _directions(w: ArrayLike) -> NDArray[np.floating]:
    arr = np.asarray(w)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    return np.ascontiguousarray(arr.reshape(-1, 3))


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _geometry_row(ix: float, iy: float, iz: float, ox: float, oy: float, oz: float,
                  out: F64, n: int) -> None:  # pragma: no cover
    li = np.sqrt(ix * ix + iy * iy + iz * iz)
    lo = np.sqrt(ox * ox + oy * oy + oz * oz)
    li = 1.0 / max(li, 1e-30)
    lo = 1.0 / max(lo, 1e-30)
    ix, iy, iz = ix * li, iy * li, iz * li
    ox, oy, oz = ox * lo, oy * lo, oz * lo
    hx, hy, hz = ix + ox, iy + oy, iz + oz
    lh = 1.0 / max(np.sqrt(hx * hx + hy * hy + hz * hz), 1e-30)
    hx, hy, hz = hx * lh, hy * lh, hz * lh
    if iz > 0.0 and oz > 0.0:
        out[n, 0] = iz
        out[n, 1] = oz
        out[n, 3] = max(1.0 - iz * iz, 0.0) / (iz * iz)
        out[n, 4] = max(1.0 - oz * oz, 0.0) / (oz * oz)
    else:
        out[n, 0] = 0.0
        out[n, 1] = 1.0
        out[n, 3] = 0.0
        out[n, 4] = 0.0
    c = min(max(hz, 0.0), 1.0)
    out[n, 2] = c * c
    d = 1.0 - min(max(ix * hx + iy * hy + iz * hz, 0.0), 1.0)
    out[n, 5] = d * d * d * d * d


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _geometry(
    wi: NDArray[np.floating], wo: NDArray[np.floating], out: F64
) -> None:  # pragma: no cover
    for n in range(wi.shape[0]):
        _geometry_row(float(wi[n, 0]), float(wi[n, 1]), float(wi[n, 2]),
                      float(wo[n, 0]), float(wo[n, 1]), float(wo[n, 2]), out, n)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _geometry_framed(
    texel: I64, frames: F64, wi: NDArray[np.floating], wo: NDArray[np.floating], out: F64
) -> None:  # pragma: no cover
    """``_geometry`` of the directions taken into each sample's texel frame first
    (``frames[t]`` rows: tangent, bitangent, normal in the sample's own local frame)."""
    for n in range(wi.shape[0]):
        f = frames[texel[n]]
        a0, a1, a2 = float(wi[n, 0]), float(wi[n, 1]), float(wi[n, 2])
        b0, b1, b2 = float(wo[n, 0]), float(wo[n, 1]), float(wo[n, 2])
        _geometry_row(f[0, 0] * a0 + f[0, 1] * a1 + f[0, 2] * a2,
                      f[1, 0] * a0 + f[1, 1] * a1 + f[1, 2] * a2,
                      f[2, 0] * a0 + f[2, 1] * a1 + f[2, 2] * a2,
                      f[0, 0] * b0 + f[0, 1] * b1 + f[0, 2] * b2,
                      f[1, 0] * b0 + f[1, 1] * b1 + f[1, 2] * b2,
                      f[2, 0] * b0 + f[2, 1] * b1 + f[2, 2] * b2, out, n)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _rotate(texel: I64, frames: F64, w: NDArray[np.floating],
            out: NDArray[np.floating]) -> None:  # pragma: no cover
    for n in range(w.shape[0]):
        f = frames[texel[n]]
        a0, a1, a2 = float(w[n, 0]), float(w[n, 1]), float(w[n, 2])
        for r in range(3):
            out[n, r] = f[r, 0] * a0 + f[r, 1] * a1 + f[r, 2] * a2


def normal_frames(normal: ArrayLike) -> F64:
    """(T, 3, 3) rows ``t, b, n``: the frame whose +z is the local unit ``normal`` (a
    texel's refined normal in its own frame), ``t`` the local x axis made orthogonal to ``n``
    (the y axis where x is within 0.1 of parallel to it), ``b = n × t``. The identity for
    ``n = +z``. The viewer and the package readers build the same frame."""
    n = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    use_y = np.abs(n[:, 0]) > 0.9
    axis = np.zeros_like(n)
    axis[~use_y, 0] = 1.0
    axis[use_y, 1] = 1.0
    t = axis - np.sum(axis * n, axis=1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.ascontiguousarray(np.stack([t, np.cross(n, t), n], axis=1))


def framed_geometry(texel: ArrayLike, frames: F64 | None, wi: ArrayLike, wo: ArrayLike) -> F64:
    """:func:`geometry` of ``(wi, wo)`` in the texels' frames (``frames`` None: as given)."""
    i, o, out = _pairs(wi, wo)
    if frames is None:
        _geometry(i, o, out)
    else:
        t = np.ascontiguousarray(np.asarray(texel, dtype=np.int64).reshape(-1))
        _geometry_framed(t, np.ascontiguousarray(frames, dtype=np.float64), i, o, out)
    return out


def rotate(texel: ArrayLike, frames: F64, w: ArrayLike) -> NDArray[np.float32]:
    """Directions ``w`` (N, 3) in their texels' ``frames`` (float32, as samples hold them)."""
    d = _directions(w)
    out = np.empty(d.shape, dtype=np.float32)
    t = np.ascontiguousarray(np.asarray(texel, dtype=np.int64).reshape(-1))
    _rotate(t, np.ascontiguousarray(frames, dtype=np.float64), d, out)
    return out


def _pairs(wi: ArrayLike, wo: ArrayLike
           ) -> tuple[NDArray[np.floating], NDArray[np.floating], F64]:
    """``wi``, ``wo`` as (N, 3) arrays of one float dtype, and the (N, 6) output."""
    i = _directions(wi)
    o = _directions(wo)
    if i.shape != o.shape:
        raise ValueError(f"wi and wo shapes differ: {i.shape}, {o.shape}")
    if i.dtype != o.dtype:
        i = i.astype(np.float64)
        o = o.astype(np.float64)
    return i, o, np.empty((i.shape[0], _GEO))


def geometry(wi: ArrayLike, wo: ArrayLike) -> F64:
    """Per-pair terms (N, 6): cos θi, cos θo, cos²θh, tan²θi, tan²θo, s (float64).

    Pairs with a direction at or below the horizon get cos θi = 0, which
    makes every basis function 0 there.
    """
    i, o, out = _pairs(wi, wo)
    _geometry(i, o, out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _basis(geo: F64, n: int, alpha: float) -> tuple[float, float, float]:  # pragma: no cover
    """BRDF basis at one pair: 1/π, spec·(1 − s), spec·s (0 below the horizon)."""
    ci = geo[n, 0]
    if ci <= 0.0:
        return 0.0, 0.0, 0.0
    a2 = alpha * alpha
    den = geo[n, 2] * (a2 - 1.0) + 1.0
    d = a2 / (np.pi * den * den)
    g = 1.0 / (0.5 * np.sqrt(1.0 + a2 * geo[n, 3]) + 0.5 * np.sqrt(1.0 + a2 * geo[n, 4]))
    spec = d * g / (4.0 * ci * geo[n, 1])
    s = geo[n, 5]
    return 1.0 / np.pi, spec * (1.0 - s), spec * s


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _brdf_basis(geo: F64, alpha: F64, out: F64) -> None:  # pragma: no cover
    for n in range(geo.shape[0]):
        x0, x1, x2 = _basis(geo, n, alpha[n])
        out[n, 0] = x0
        out[n, 1] = x1
        out[n, 2] = x2


def brdf_basis(geo: F64, alpha: ArrayLike) -> F64:
    """BRDF basis (N, 3): 1/π, spec·(1 − s), spec·s with spec = D G2 / (4 cos θi cos θo)."""
    al = np.ascontiguousarray(np.broadcast_to(np.asarray(alpha, dtype=np.float64), geo.shape[:1]))
    out = np.empty((geo.shape[0], 3))
    _brdf_basis(np.ascontiguousarray(geo), al, out)
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _accumulate(
    texel: I64,
    geo: F64,
    weight: F64,
    value: F64,
    alpha: F64,
    active: NDArray[np.bool_],
    A: F64,
    B: F64,
) -> None:  # pragma: no cover - compiled
    """Per-texel normal equations of the value basis at the texel's α (active texels only).

    ``A[t]`` packs Σ w x xᵀ (a00 a01 a02 a11 a12 a22), ``B[t, 3j + k]`` is
    Σ w x_j v_k, with x = cos θi · the BRDF basis. Both are added to.
    """
    for n in range(texel.shape[0]):
        w = weight[n]
        t = texel[n]
        if w == 0.0 or not active[t]:
            continue
        x0, x1, x2 = _basis(geo, n, alpha[t])
        ci = geo[n, 0]
        x0 *= ci
        x1 *= ci
        x2 *= ci
        A[t, 0] += w * x0 * x0
        A[t, 1] += w * x0 * x1
        A[t, 2] += w * x0 * x2
        A[t, 3] += w * x1 * x1
        A[t, 4] += w * x1 * x2
        A[t, 5] += w * x2 * x2
        for k in range(3):
            v = w * value[n, k]
            B[t, k] += x0 * v
            B[t, 3 + k] += x1 * v
            B[t, 6 + k] += x2 * v


# ============================================================================ NNLS


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _nnls3(A: F64, b: F64, const: F64, theta: F64, obj: F64) -> None:  # pragma: no cover
    """Exact 3-unknown NNLS per texel and channel by enumerating the active sets.

    Minimises ``const − 2 bᵀθ + θᵀAθ`` over θ ≥ 0. For every non-empty subset
    S of {0, 1, 2} the stationary point of the sub-problem is solved in closed
    form; when it is ≥ 0 (feasible) its objective is ``const − b_Sᵀθ_S``. The
    NNLS optimum is the feasible candidate of lowest objective (the empty set,
    θ = 0, always is one). Near-singular sub-systems are skipped.
    """
    eps = 1e-12
    for t in range(A.shape[0]):
        a00, a01, a02, a11, a12, a22 = A[t, 0], A[t, 1], A[t, 2], A[t, 3], A[t, 4], A[t, 5]
        # 3×3 cofactors (shared by the channels)
        c00 = a11 * a22 - a12 * a12
        c01 = a02 * a12 - a01 * a22
        c02 = a01 * a12 - a02 * a11
        c11 = a00 * a22 - a02 * a02
        c12 = a02 * a01 - a00 * a12
        c22 = a00 * a11 - a01 * a01
        det3 = a00 * c00 + a01 * c01 + a02 * c02
        ok3 = det3 > eps * a00 * a11 * a22
        for k in range(3):
            b0, b1, b2 = b[t, 0, k], b[t, 1, k], b[t, 2, k]
            best = const[t, k]
            x0 = 0.0
            x1 = 0.0
            x2 = 0.0
            # singletons
            if a00 > 0.0 and b0 > 0.0:
                y = b0 / a00
                f = const[t, k] - b0 * y
                if f < best:
                    best, x0, x1, x2 = f, y, 0.0, 0.0
            if a11 > 0.0 and b1 > 0.0:
                y = b1 / a11
                f = const[t, k] - b1 * y
                if f < best:
                    best, x0, x1, x2 = f, 0.0, y, 0.0
            if a22 > 0.0 and b2 > 0.0:
                y = b2 / a22
                f = const[t, k] - b2 * y
                if f < best:
                    best, x0, x1, x2 = f, 0.0, 0.0, y
            # pairs
            if c22 > eps * a00 * a11:
                y0 = (a11 * b0 - a01 * b1) / c22
                y1 = (a00 * b1 - a01 * b0) / c22
                if y0 >= 0.0 and y1 >= 0.0:
                    f = const[t, k] - b0 * y0 - b1 * y1
                    if f < best:
                        best, x0, x1, x2 = f, y0, y1, 0.0
            if c11 > eps * a00 * a22:
                y0 = (a22 * b0 - a02 * b2) / c11
                y2 = (a00 * b2 - a02 * b0) / c11
                if y0 >= 0.0 and y2 >= 0.0:
                    f = const[t, k] - b0 * y0 - b2 * y2
                    if f < best:
                        best, x0, x1, x2 = f, y0, 0.0, y2
            if c00 > eps * a11 * a22:
                y1 = (a22 * b1 - a12 * b2) / c00
                y2 = (a11 * b2 - a12 * b1) / c00
                if y1 >= 0.0 and y2 >= 0.0:
                    f = const[t, k] - b1 * y1 - b2 * y2
                    if f < best:
                        best, x0, x1, x2 = f, 0.0, y1, y2
            if ok3:
                y0 = (c00 * b0 + c01 * b1 + c02 * b2) / det3
                y1 = (c01 * b0 + c11 * b1 + c12 * b2) / det3
                y2 = (c02 * b0 + c12 * b1 + c22 * b2) / det3
                if y0 >= 0.0 and y1 >= 0.0 and y2 >= 0.0:
                    f = const[t, k] - b0 * y0 - b1 * y1 - b2 * y2
                    if f < best:
                        best, x0, x1, x2 = f, y0, y1, y2
            theta[t, 0, k] = x0
            theta[t, 1, k] = x1
            theta[t, 2, k] = x2
            obj[t, k] = best


def nnls3(A: F64, b: F64, const: F64) -> tuple[F64, F64]:
    """min over θ ≥ 0 of ``const_k − 2 b_kᵀθ_k + θ_kᵀ A θ_k``, per texel and channel.

    ``A`` (T, 6) packed symmetric PSD (a00 a01 a02 a11 a12 a22), ``b``
    (T, 3, 3) as [texel, basis, channel], ``const`` (T, 3). Returns θ (T, 3, 3)
    and the objective (T, 3).
    """
    t = A.shape[0]
    theta = np.empty((t, 3, 3))
    obj = np.empty((t, 3))
    _nnls3(
        np.ascontiguousarray(A, dtype=np.float64),
        np.ascontiguousarray(b, dtype=np.float64),
        np.ascontiguousarray(const, dtype=np.float64),
        theta,
        obj,
    )
    return theta, obj


def ill_conditioned(A: F64, rcond: float = 1e-10) -> NDArray[np.bool_]:
    """Texels whose 3×3 normal matrix, scaled to a unit diagonal, is numerically singular."""
    d = np.stack([A[:, _SYM[j][j]] for j in range(3)], 1)
    zero = np.any(d <= 0, axis=1)
    inv = 1.0 / np.sqrt(np.where(d > 0, d, 1.0))
    c01 = A[:, 1] * inv[:, 0] * inv[:, 1]
    c02 = A[:, 2] * inv[:, 0] * inv[:, 2]
    c12 = A[:, 4] * inv[:, 1] * inv[:, 2]
    det = 1.0 + 2.0 * c01 * c02 * c12 - c01**2 - c02**2 - c12**2
    return np.asarray(zero | (det < rcond))


def quadratic_value(A: F64, b: F64, const: F64, theta: F64) -> F64:
    """``Σ_k const_k − 2 b_kᵀθ_k + θ_kᵀAθ_k`` per texel (T,)."""
    x0, x1, x2 = theta[:, 0, :], theta[:, 1, :], theta[:, 2, :]
    quad = (
        A[:, 0:1] * x0 * x0
        + A[:, 3:4] * x1 * x1
        + A[:, 5:6] * x2 * x2
        + 2.0 * (A[:, 1:2] * x0 * x1 + A[:, 2:3] * x0 * x2 + A[:, 4:5] * x1 * x2)
    )
    lin = b[:, 0, :] * x0 + b[:, 1, :] * x1 + b[:, 2, :] * x2
    return np.asarray((const - 2.0 * lin + quad).sum(1))


# ============================================================================ the fit


class _Problem:
    """The training samples in the form the passes use, plus per-texel totals."""

    def __init__(self, samples: Samples, n_texels: int) -> None:
        texel = np.ascontiguousarray(samples.texel, dtype=np.int64)
        if texel.size and (texel.min() < 0 or texel.max() >= n_texels):
            raise ValueError(f"texel index out of range [0, {n_texels})")
        weight = np.asarray(samples.weight, dtype=np.float64)
        if np.any(~np.isfinite(weight)) or np.any(weight < 0):
            raise ValueError("weights must be finite and >= 0")
        value = np.asarray(samples.value, dtype=np.float64)
        if not np.all(np.isfinite(value[weight > 0])):
            raise ValueError("values of weighted samples must be finite")
        value = np.where(weight[:, None] > 0, value, 0.0)
        self.texel = texel
        self.wi = samples.wi
        self.wo = samples.wo
        self.weight = np.ascontiguousarray(weight)
        self.value = np.ascontiguousarray(value)
        self.n_texels = n_texels
        t = n_texels
        w = self.weight
        self.wsum: F64 = np.bincount(texel, w, t).astype(np.float64)
        self.w2sum: F64 = np.bincount(texel, w * w, t).astype(np.float64)
        self.yy: F64 = np.stack([np.bincount(texel, w * value[:, k] ** 2, t) for k in range(3)], 1)
        self.n_eff = np.where(
            self.w2sum > 0, self.wsum**2 / np.where(self.w2sum > 0, self.w2sum, 1.0), 0.0
        )
        self._set_geometry(np.ascontiguousarray(geometry(samples.wi, samples.wo)))
        self.total_w = float(w.sum())
        self.total_yy = float(self.yy.sum())
        # weight of one typical sample of the texel (global mean where it has none)
        has = self.n_eff > 0
        glob_w = self.total_w / max(float(self.n_eff.sum()), 1e-300)
        self.mean_w: F64 = np.where(has, self.wsum / np.where(has, self.n_eff, 1.0), glob_w)

    def _set_geometry(self, geo: F64) -> None:
        """The per-pair terms and what depends on them: each texel's best diffuse-only fit."""
        self.geo = geo
        t, w, texel, value = self.n_texels, self.weight, self.texel, self.value
        ci = geo[:, 0]
        den = np.bincount(texel, w * ci * ci, t)
        num = np.stack([np.bincount(texel, w * ci * value[:, k], t) for k in range(3)], 1)
        self.lambert = np.where(den[:, None] > 0, num / np.where(den > 0, den, 1.0)[:, None], 0.0)
        pos = np.maximum(num, 0.0)
        explained = np.where(
            den[:, None] > 0, pos * pos / np.where(den > 0, den, 1.0)[:, None], 0.0
        )
        self.lambert_loss = np.maximum(self.yy - explained, 0.0).sum(1)  # best diffuse-only fit

    def framed(self, frames: F64) -> _Problem:
        """The same samples with their directions in the texels' ``frames`` (a shallow copy:
        only the geometry and the diffuse-only fits are new)."""
        other = copy.copy(self)
        other._set_geometry(framed_geometry(self.texel, frames, self.wi, self.wo))
        return other

    def with_geometry_only(self, frames: F64) -> _Problem:
        """As :meth:`framed`, without the diffuse-only fits (a search pass needs only the
        geometry)."""
        other = copy.copy(self)
        other.geo = framed_geometry(self.texel, frames, self.wi, self.wo)
        return other

    def normal_equations(self, alpha: F64, active: NDArray[np.bool_]) -> tuple[F64, F64]:
        """Per-texel A (T, 6) and b (T, 3, 3) at per-texel α (0 for inactive texels)."""
        t = self.n_texels
        A = np.zeros((t, 6))
        B = np.zeros((t, 9))
        _accumulate(
            self.texel,
            self.geo,
            self.weight,
            self.value,
            np.ascontiguousarray(alpha, dtype=np.float64),
            np.ascontiguousarray(active),
            A,
            B,
        )
        return A, B.reshape(t, 3, 3)


class _Prior:
    """Per-texel prior targets and strengths (see the module docstring)."""

    def __init__(
        self,
        lam: F64,
        mean_w: F64,
        wsum: F64,
        energy: F64,
        theta: F64,
        log_alpha: F64,
        log_grid: F64,
        m_table: F64,
    ) -> None:
        self.lam = lam  # (T,) prior_weight · mean weight
        self.mean_w = mean_w  # (T,) Σw / n_eff
        self.wsum = wsum  # (T,) Σ w
        self.energy = energy  # (T,) E_t
        self.theta = theta  # (T, 3, 3) targets
        self.log_alpha = log_alpha  # (T,) targets
        self.log_grid = log_grid  # (G,)
        self.m_table = m_table  # (G, 3): global M_j at the grid values

    def curvature(self, A: F64, log_alpha: F64) -> F64:
        """``M_tj(α)`` (T, 3): the texel's mean squared basis with one global sample mixed in."""
        glob = np.stack(
            [np.interp(log_alpha, self.log_grid, self.m_table[:, j]) for j in range(3)], 1
        )
        own = np.stack([A[:, _SYM[j][j]] for j in range(3)], 1)
        mean_w = self.mean_w
        return np.asarray((own + glob * mean_w[:, None]) / (self.wsum + mean_w)[:, None])

    def apply(self, A: F64, b: F64, const: F64, log_alpha: F64) -> tuple[F64, F64, F64, F64]:
        """Regularised system and the α part of the penalty (T,)."""
        m = self.lam[:, None] * self.curvature(A, log_alpha)  # (T, 3)
        A2 = A.copy()
        for j in range(3):
            A2[:, _SYM[j][j]] += m[:, j]
        b2 = b + m[:, :, None] * self.theta
        c2 = const + np.einsum("tj,tjk->tk", m, self.theta**2)
        span = max(self.log_grid[-1] - self.log_grid[0], 1e-12)
        pen = self.lam * self.energy * ((log_alpha - self.log_alpha) / span) ** 2
        return A2, b2, c2, pen


#: a lobe predicting, at the mirror direction of one of its texel's lights, more than this
#: many times the largest value the texel observed has a peak its samples never saw
PEAK_RATIO = 10.0
#: ln α offsets from a texel's current α at which the normal search scores a candidate
NORMAL_ALPHA_STEPS = (0.0, -0.7, -1.4, 0.7)
#: ... and in the compass steps after the coarse pattern
NORMAL_FINE_ALPHA_STEPS = (0.0, -0.35, 0.35)
#: stages whose reports are not iterates (a grid value's state): no ``snapshot``
_SEARCH_STAGES = frozenset({"grid", "grid-prior", "normals"})


class _Stop(Exception):
    pass


class _State:
    """Current per-texel solution: θ (T, 3, 3), ln α, objective, data loss, grid index."""

    def __init__(self, theta: F64, log_alpha: F64, f: F64, data: F64, g: I64, f_all: F64) -> None:
        self.theta = theta
        self.log_alpha = log_alpha
        self.f = f
        self.data = data
        self.g = g
        self.f_all = f_all  # (G, T) objective at every grid value

    def merge(self, other: _State, where: NDArray[np.bool_]) -> None:
        self.theta[where] = other.theta[where]
        self.log_alpha = np.where(where, other.log_alpha, self.log_alpha)
        self.f = np.where(where, other.f, self.f)
        self.data = np.where(where, other.data, self.data)
        self.g = np.where(where, other.g, self.g)
        self.f_all[:, where] = other.f_all[:, where]


class Microfacet:
    """Per-texel GGX lobe (diffuse, F0, F90, roughness), optional SSF residual.

    Parameters
    ----------
    roughness_grid : values of the log grid of roughness ``r`` (α = r²).
    roughness_range : ``(r_min, r_max)`` of the grid; the refinement stays inside. A
        capture's views and lights lie 10–20° apart, so a lobe sharper than r ≈ 0.1
        (α = 0.01) is not identifiable: at r_min = 0.03 matte texels of the Mitsuba coaxial
        capture fitted noise spikes (capacity BRDF error 9 % on matte, 3 % at 0.1).
    refine : refine α per texel after the grid (safeguarded parabolic search in ln α).
    min_samples : effective samples a texel needs to count as well determined
        (to inform the prior of others).
    prior_weight : strength of the prior in typical samples (0: no prior).
    prior_neighbours : well-determined texels, nearest in appearance, whose
        median is a texel's prior target.
    residual_components : SSF components fitted to the residual (0: none).
    residual_params : further ``SSF`` keyword arguments for the residual.
    max_iter : refinement steps at most.
    tol : bracket width in ``ln α`` that ends the refinement of a texel.
    lobe_penalty : scale of the BIC test that keeps a texel's lobe (0: always keep).
    edge_weight : pull of F90 towards 1 (physical Schlick), in typical samples
        of the Fresnel basis, on every texel (0: F90 free).
    refine_normals : search each well-determined texel's normal (module docstring,
        "Normals") and fit its lobe in the refined frame; the material stores the normals.
    normal_search_deg : the widest tilt the normal search tries, degrees.
    normal_penalty : scale of the BIC test that keeps a texel's tilted normal (0: keep
        every improvement).
    roughness_slack : how much worse (in units of the texel's σ̂²) a wider lobe may fit
        where the texel's own lobe has a peak its samples never saw ("Unseen peaks"; 0:
        keep the best α).
    max_reflectance : upper bound of the diffuse albedo ``a``, F0 ``b`` and F90 ``c``
        (1: physically plausible, energy-conserving lobes; None: only ``≥ 0``). Without
        it a texel whose samples hold one mixed-pixel highlight fits a mirror-sharp lobe
        with F0 ≈ 1e5 that lights up held-out images (measured on the Mitsuba dome).
    seed : seed of the residual SSF (the base fit is deterministic).
    """

    #: JSON Schema bounds of the parameters (``GET /v1/models``), as :meth:`check_params`
    param_bounds: ClassVar[dict[str, dict[str, float]]] = {
        "normal_search_deg": {"exclusiveMinimum": 0, "maximum": 60},
        "normal_penalty": {"minimum": 0}, "roughness_slack": {"minimum": 0}}

    def __init__(
        self,
        *,
        roughness_grid: int = 24,
        roughness_range: tuple[float, float] = (0.1, 1.0),
        refine: bool = True,
        min_samples: int = 6,
        prior_weight: float = 1.0,
        prior_neighbours: int = 8,
        residual_components: int = 0,
        residual_params: dict[str, Any] | None = None,
        max_iter: int = 20,
        tol: float = 1e-3,
        lobe_penalty: float = 1.0,
        edge_weight: float = 0.0,
        roughness_slack: float = 16.0,
        refine_normals: bool = False,
        normal_search_deg: float = 30.0,
        normal_penalty: float = 4.0,
        max_reflectance: float | None = 1.0,
        seed: int = 0,
    ) -> None:
        self.roughness_grid = roughness_grid
        self.roughness_range = roughness_range
        self.refine = refine
        self.min_samples = min_samples
        self.prior_weight = prior_weight
        self.prior_neighbours = prior_neighbours
        self.residual_components = residual_components
        self.residual_params = residual_params
        self.max_iter = max_iter
        self.tol = tol
        self.lobe_penalty = lobe_penalty
        self.edge_weight = edge_weight
        self.roughness_slack = roughness_slack
        self.refine_normals = refine_normals
        self.normal_search_deg = normal_search_deg
        self.normal_penalty = normal_penalty
        self.max_reflectance = max_reflectance
        self.seed = seed

    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as JSON-able values (a job's parameter record)."""
        out = get_params(self)
        out["roughness_range"] = [float(x) for x in self.roughness_range]
        out["residual_params"] = dict(self.residual_params or {})
        if isinstance(out["residual_params"].get("knots"), tuple):
            out["residual_params"]["knots"] = list(out["residual_params"]["knots"])
        return out

    def set_params(self, **params: Any) -> Microfacet:
        names = param_names(type(self))
        for name, value in params.items():
            if name not in names:
                raise ValueError(f"unknown parameter {name!r}")
            setattr(self, name, value)
        return self

    def check_params(self) -> None:
        """Raise :class:`~fitting.base.InvalidParams` (naming the parameter) for values no
        fit can use."""
        self._validate()

    def _validate(self) -> tuple[float, float]:
        try:
            lo, hi = (float(x) for x in self.roughness_range)
        except (TypeError, ValueError):
            raise InvalidParams(f"roughness_range must be two numbers (lo, hi), got "
                                f"{self.roughness_range!r}", "roughness_range") from None
        if not (0 < lo < hi <= 4.0):
            raise InvalidParams(
                f"roughness_range must satisfy 0 < lo < hi <= 4, got {self.roughness_range}",
                "roughness_range")
        checks: tuple[tuple[str, Callable[[Any], bool], str], ...] = (
            ("roughness_grid", lambda v: _number(v) and int(v) >= 3, "an integer >= 3"),
            ("prior_weight", lambda v: _number(v) and v >= 0, "a number >= 0"),
            ("min_samples", lambda v: _number(v) and v >= 0, "a number >= 0"),
            ("prior_neighbours", lambda v: _number(v) and v >= 1, "an integer >= 1"),
            ("residual_components", lambda v: _number(v) and v >= 0, "an integer >= 0"),
            ("max_iter", lambda v: _number(v) and v >= 0, "an integer >= 0"),
            ("tol", lambda v: _number(v) and v > 0, "a number > 0"),
            ("refine_normals", lambda v: isinstance(v, bool), "true or false"),
            ("roughness_slack", lambda v: _number(v) and v >= 0, "a number >= 0"),
            ("normal_search_deg", lambda v: _number(v) and 0 < v <= 60, "a number in (0, 60]"),
            ("normal_penalty", lambda v: _number(v) and v >= 0, "a number >= 0"),
            ("max_reflectance", lambda v: v is None or (_number(v) and v > 0),
             "a number > 0 (or null)"),
        )
        for name, ok, what in checks:
            if not ok(getattr(self, name)):
                raise InvalidParams(f"{name} must be {what}, got {getattr(self, name)!r}", name)
        if self.residual_components > 0:
            try:
                self._residual_model().check_params()
            except (TypeError, ValueError) as exc:
                raise InvalidParams(f"residual_params: {exc}", "residual_params") from None
        return lo, hi

    def _residual_model(self) -> SSF:
        params = dict(self.residual_params or {})
        if isinstance(params.get("knots"), list):
            params["knots"] = tuple(params["knots"])
        params.setdefault("seed", int(self.seed))
        return SSF(components=int(self.residual_components), **params)

    # ------------------------------------------------------------------ fit

    def fit(
        self,
        samples: Samples,
        n_texels: int,
        callback: Callback | None = None,
        eval_set: Samples | None = None,
        *,
        backend: str | None = None,
        threads: int | None = None,
    ) -> Microfacet:
        """Fit the base (and the residual SSF); see the module docstring.

        ``callback(iteration, info)`` runs after every grid value, every
        refinement step, the final base and every residual SSF sweep; ``info``
        has ``stage`` (``grid``, ``grid-prior``, ``refine``, ``base``,
        ``residual``), ``ser``, ``rms``, ``seconds`` (and ``eval_ser``,
        ``eval_rms`` with ``eval_set``) and, except during the grid search,
        ``snapshot``: a function returning the current material as ``to_arrays`` does
        (a caller can keep the best iterate); return True to stop (the fit keeps
        the best parameters so far and skips the remaining stages).
        ``backend`` and ``threads`` are those of the residual SSF's sample passes (the
        base fit's passes are serial numba kernels).
        """
        lo, hi = self._validate()
        n_texels = int(n_texels)
        t0 = time.perf_counter()
        prob = _Problem(samples, n_texels)
        self.history_: list[dict[str, Any]] = []
        self.stopped_ = False
        self.n_iter_ = 0
        self._iteration = 0
        self._callback = callback
        self._eval_set = eval_set
        self._t_last = t0
        log_grid = 2.0 * np.log(np.geomspace(lo, hi, int(self.roughness_grid)))
        self.n_texels_ = n_texels
        self.residual_: SSF | None = None
        self.borrowed_ = np.zeros(n_texels, dtype=bool)
        self.lobeless_ = np.zeros(n_texels, dtype=bool)
        self.widened_ = np.zeros(n_texels, dtype=bool)
        self.normal_: F64 | None = None
        self._frames: F64 | None = None
        self._data = np.zeros(n_texels)
        self._live: _State | None = None  # the state _base works on (a stop keeps it)
        self._log_grid = log_grid
        try:
            # with the normal search the α refinement waits for the refined frames (its
            # iterates are what a job's early stopping judges: a stop there would end the
            # fit before the search)
            self._base(prob, log_grid, refine=self.refine and not self.refine_normals)
            if self.refine_normals and self._live is not None:
                frames = self._search_normals(prob, self._live)
                if frames is not None:
                    # the base fit again, every sample in its texel's refined frame; the
                    # normals as a package stores them (float32), so a material read back
                    # builds the very frames it was fitted in
                    self.normal_ = np.ascontiguousarray(frames[:, 2, :].astype(np.float32),
                                                        dtype=np.float64)
                    self._frames = normal_frames(self.normal_)
                    prob = prob.framed(self._frames)
                    self._live = None  # a stop inside the grid: the arrays _base last set
                    self._base(prob, log_grid)
                elif self.refine:
                    self._refine(prob, self._live, log_grid, self._prior)
        except _Stop:
            self.stopped_ = True
        state = self._live
        if self.roughness_slack > 0 and state is not None:
            self._widen(prob, state, log_grid)
        if self.lobe_penalty > 0 and state is not None:
            self._select_lobes(prob, state, float(hi))
        self._report(prob, "base", extra={"seconds_total": time.perf_counter() - t0}, force=True)
        if self.residual_components > 0 and not self.stopped_:
            self._fit_residual(samples, n_texels, prob, backend, threads)
        self.seconds_ = time.perf_counter() - t0
        return self

    def _base(self, prob: _Problem, log_grid: F64, refine: bool | None = None) -> None:
        """Grid search, the prior and the α refinement: the lobe of every texel, in
        ``self._live`` from the end of the grid on (the later stages change it in place, so
        a stop inside them leaves the state they reached)."""
        # 1. grid search without prior, every texel (informs the prior)
        self._m_table = np.zeros((log_grid.size, 3))
        every = np.ones(prob.n_texels, dtype=bool)
        state = self._grid(prob, log_grid, None, every, "grid", fill=True)
        self._live = state
        prior = None
        if self.prior_weight > 0:
            prior = self._make_prior(prob, state, log_grid, self._m_table)
            if self.borrowed_.any():
                # 2. again with the prior, for the texels that borrow
                again = self._grid(prob, log_grid, prior, self.borrowed_, "grid-prior")
                state.merge(again, self.borrowed_)
                self._set_state(state)
        self._prior = prior
        if self.refine if refine is None else refine:
            self._refine(prob, state, log_grid, prior)

    def _search_normals(self, prob: _Problem, state: _State) -> F64 | None:
        """Each well-determined texel's normal by pattern search at its fitted α (module
        docstring, "Normals"); the texels' frames, or None where no tilt passes the test."""
        t = prob.n_texels
        eligible = (~self.borrowed_) & (prob.wsum > 0) & (prob.n_eff >= float(self.min_samples))
        if not eligible.any():
            return None
        up = np.zeros((t, 3))
        up[:, 2] = 1.0
        # the untilted normal at its refined α (no callback: these are not iterates a
        # caller judges, and a stop here would end the fit before the search): a tilt must
        # beat that optimum, not the grid's
        base = _State(state.theta.copy(), state.log_alpha.copy(), state.f.copy(),
                      state.data.copy(), state.g.copy(), state.f_all.copy())
        if self.refine:
            callback, self._callback = self._callback, None
            try:
                self._refine(prob, base, self._log_grid, self._prior)
            finally:
                self._callback = callback
        f0 = base.f
        best = f0.copy()
        log_alpha = base.log_alpha.copy()
        best_la = log_alpha.copy()
        normal = up.copy()
        wide = math.radians(float(self.normal_search_deg))
        # a coarse pattern once (scored at α and 2×, ½×, ¼× α), then compass steps of 1/6,
        # 1/12, 1/24, 1/48 of it (scored at α and α·e^±0.35), each repeated (moving the
        # centre) while it still improves some texel, at most twice
        coarse = ((wide / 3, 6, 0.0), (2 * wide / 3, 12, 0.5), (wide, 12, 0.0))
        stages: list[tuple[tuple[tuple[float, int, float], ...], tuple[float, ...], bool]] = [
            (coarse, NORMAL_ALPHA_STEPS, False)]
        for level in range(4):
            ring = ((wide / (6 * 2**level), 6, 0.5 * (level % 2)),)
            stages += [(ring, NORMAL_FINE_ALPHA_STEPS, False), (ring, NORMAL_FINE_ALPHA_STEPS, True)]
        moved = True
        for rings, steps, repeat in stages:
            if repeat and not moved:
                continue  # a repeat of a compass step that moved nothing
            before = best.copy()
            frame = normal_frames(normal)
            e1, e2 = frame[:, 0], frame[:, 1]
            centre = normal.copy()
            for tilt, m, shift in rings:
                for k in range(m):
                    phi = 2.0 * math.pi * (k + shift) / m
                    cand = math.cos(tilt) * centre + math.sin(tilt) * (
                        math.cos(phi) * e1 + math.sin(phi) * e2)
                    cand[~eligible] = up[~eligible]
                    p = prob.with_geometry_only(normal_frames(cand))
                    for step in steps:
                        la = np.clip(log_alpha + step, self._log_grid[0], self._log_grid[-1])
                        _, f, _, _ = self._solve_at(p, la, None, eligible, bound=best)
                        better = eligible & (f < best)
                        normal[better] = cand[better]
                        best_la = np.where(better, la, best_la)
                        best = np.where(better, f, best)
                    del p  # one candidate's per-sample terms at a time, not two
            log_alpha = best_la.copy()
            moved = bool(np.any(best < before))
            self._report(prob, "normals", extra={
                "tilted": int(np.count_nonzero(eligible & (normal[:, 2] < 1.0)))})
        # a tilt keeps only where it pays for its two unknowns (BIC, as the lobe test)
        n_values = 3.0 * prob.n_eff
        dof = n_values - 12.0
        sigma2 = best / np.where(dof > 0, dof, 1.0)
        penalty = float(self.normal_penalty) * 2.0 * np.log(np.maximum(n_values, math.e)) * sigma2
        keep = eligible & (dof > 0) & (f0 - best > penalty)
        if not keep.any():
            return None
        normal[~keep] = up[~keep]
        return normal_frames(normal)

    def _peak_ratio(self, prob: _Problem, state: _State) -> F64:
        """Per texel: the largest value its lobe predicts at the mirror direction of any of
        its training lights, over the largest value it observed (0 without samples)."""
        t = prob.n_texels
        peak = np.zeros(t)
        alpha = np.exp(state.log_alpha)
        frames = self._frames
        block = 1 << 14  # ≈ 150 B a sample of temporaries: a few MiB
        for a in range(0, prob.texel.shape[0], block):
            tt = prob.texel[a:a + block]
            wi = np.asarray(prob.wi[a:a + block], dtype=np.float64)
            if frames is not None:
                wi = rotate(tt, frames, wi).astype(np.float64)
            geo = geometry(wi, wi * np.array([-1.0, -1.0, 1.0]))
            x = brdf_basis(geo, alpha[tt]) * geo[:, :1]
            v = np.einsum("nj,njk->nk", x, state.theta[tt]).max(axis=1)
            np.maximum.at(peak, tt, np.where(prob.weight[a:a + block] > 0, v, 0.0))
        seen = np.zeros(t)
        np.maximum.at(seen, prob.texel, prob.value.max(axis=1))
        return np.asarray(np.where(seen > 0, peak / np.where(seen > 0, seen, 1.0), 0.0))

    def _widen(self, prob: _Problem, state: _State, log_grid: F64) -> None:
        """For a texel whose lobe peaks far above anything it observed (:meth:`_peak_ratio`
        over ``PEAK_RATIO``), the roughest grid value whose objective is within
        ``roughness_slack · σ̂²`` of its best (module docstring, "Unseen peaks")."""
        n_values = 3.0 * prob.n_eff
        dof = n_values - 10.0
        ok = (dof > 0) & ~self.borrowed_
        if not ok.any():
            return
        ok &= self._peak_ratio(prob, state) > PEAK_RATIO
        if not ok.any():
            return
        sigma2 = np.where(ok, state.data / np.where(dof > 0, dof, 1.0), 0.0)
        near = state.f_all <= (state.f + float(self.roughness_slack) * sigma2)[None, :]
        g = log_grid.size
        last = g - 1 - np.argmax(near[::-1], axis=0)  # the roughest grid value within it
        move = ok & near.any(axis=0) & (log_grid[last] > state.log_alpha)
        if not move.any():
            return
        la = np.where(move, log_grid[last], state.log_alpha)
        th, f, d, _ = self._solve_at(prob, la, None, move)
        state.theta[move] = th[move]
        state.f = np.where(move, f, state.f)
        state.data = np.where(move, d, state.data)
        state.log_alpha = la
        state.g = np.where(move, last, state.g)
        self.widened_ = move
        self._set_state(state)

    def _unsupported_lobes(self, prob: _Problem, data: F64) -> NDArray[np.bool_]:
        """Texels whose lobe lowers the data loss less than the BIC penalty."""
        n_values = 3.0 * prob.n_eff
        dof = n_values - 10.0
        sigma2 = data / np.where(dof > 0, dof, 1.0)
        gain = prob.lambert_loss - data
        penalty = float(self.lobe_penalty) * 7.0 * np.log(np.maximum(n_values, math.e)) * sigma2
        return np.asarray((dof > 0) & ~self.borrowed_ & (gain < penalty))

    def _select_lobes(self, prob: _Problem, state: _State, r_max: float) -> None:
        """Make the texels whose lobe the data do not support Lambertian (``lobe_penalty``)."""
        drop = self._unsupported_lobes(prob, state.data)
        self.lobeless_ = drop
        if not drop.any():
            return
        state.theta[drop, 0, :] = np.maximum(prob.lambert[drop], 0.0) * math.pi
        state.theta[drop, 1:, :] = 0.0
        state.log_alpha = np.where(drop, 2.0 * math.log(r_max), state.log_alpha)
        state.data = np.where(drop, prob.lambert_loss, state.data)
        self._set_state(state)

    def _set_state(self, state: _State) -> None:
        self.diffuse_ = np.ascontiguousarray(state.theta[:, 0, :])
        self.specular_ = np.ascontiguousarray(state.theta[:, 1, :])
        self.edge_ = np.ascontiguousarray(state.theta[:, 2, :])
        self.roughness_ = np.exp(0.5 * state.log_alpha)
        self._data = state.data

    def _solve_at(
        self,
        prob: _Problem,
        log_alpha: F64,
        prior: _Prior | None,
        active: NDArray[np.bool_],
        grid_row: int | None = None,
        bound: F64 | None = None,
    ) -> tuple[F64, F64, F64, F64]:
        """θ, full objective, data objective (T,) at per-texel ``ln α``; and A (T, 6).

        ``bound`` (T,): only a texel whose unconstrained (NNLS) objective is below it can
        be of use to the caller, so the reflectance box is solved only for those; the others
        that leave the box get an infinite objective (the box's optimum is no lower than the
        NNLS one, so none of them could have reached the bound)."""
        A, b = prob.normal_equations(np.exp(log_alpha), active)
        if grid_row is not None:  # the global M_j(α) of this grid value
            self._m_table[grid_row] = [
                A[:, _SYM[j][j]].sum() / max(prob.total_w, 1e-300) for j in range(3)
            ]
        A2, b2, c2 = A, b, prob.yy
        if self.edge_weight > 0:
            # F90 → 1 with the weight of edge_weight typical samples
            m2 = np.interp(log_alpha, self._log_grid, self._m_table[:, 2])
            m = float(self.edge_weight) * prob.mean_w * m2
            A2 = A.copy()
            A2[:, 5] += m
            b2 = b.copy()
            b2[:, 2, :] += m[:, None]
            c2 = prob.yy + m[:, None]
        pen: F64 | float = 0.0
        if prior is not None:
            A2, b2, c2, pen = prior.apply(A2, b2, c2, log_alpha)
        theta, obj = nnls3(A2, b2, c2)
        if self.max_reflectance is not None:  # the box only where the NNLS optimum leaves it
            over = np.any(theta > float(self.max_reflectance), axis=(1, 2))
            if bound is not None:
                hopeless = over & (obj.sum(1) >= bound)
                obj[hopeless] = np.inf
                over &= ~hopeless
            if over.any():
                theta[over], obj[over] = boxqp3(A2[over], b2[over], c2[over], 0.0,
                                                float(self.max_reflectance))
        if prior is None and self.edge_weight <= 0:
            total = obj.sum(1)
            return theta, total, total, A
        data = quadratic_value(A, b, prob.yy, theta)
        return theta, obj.sum(1) + pen, data, A

    def _grid(
        self,
        prob: _Problem,
        log_grid: F64,
        prior: _Prior | None,
        active: NDArray[np.bool_],
        stage: str,
        fill: bool = False,
    ) -> _State:
        """Best grid value per active texel; ``fill``: record the global ``M_j(α)``."""
        t = prob.n_texels
        state = _State(
            np.zeros((t, 3, 3)),
            np.full(t, log_grid[0]),
            np.full(t, np.inf),
            np.zeros(t),
            np.zeros(t, dtype=np.int64),
            np.empty((log_grid.size, t)),
        )
        for gi, la in enumerate(log_grid):
            log_alpha = np.full(t, la)
            th, f, d, _ = self._solve_at(prob, log_alpha, prior, active, gi if fill else None)
            state.f_all[gi] = f
            better = f < state.f
            state.f = np.where(better, f, state.f)
            state.g = np.where(better, gi, state.g)
            state.log_alpha = np.where(better, la, state.log_alpha)
            state.theta[better] = th[better]
            state.data = np.where(better, d, state.data)
            if stage == "grid":
                self._set_state(state)
            self._report(prob, stage, extra={"roughness": float(np.exp(0.5 * la))})
        return state

    def _make_prior(self, prob: _Problem, state: _State, log_grid: F64, m_table: F64) -> _Prior:
        t = prob.n_texels
        A, _ = prob.normal_equations(np.exp(state.log_alpha), np.ones(t, dtype=bool))
        borrow = (prob.n_eff < float(self.min_samples)) | (prob.wsum <= 0) | ill_conditioned(A)
        self.borrowed_ = borrow
        good = np.flatnonzero(~borrow)
        feat = np.log(np.maximum(prob.lambert, 1e-6))
        if good.size == 0:
            target = np.empty((t, 3, 3))
            target[:, 0, :] = np.maximum(prob.lambert, 0.0) * math.pi
            target[:, 1, :] = FALLBACK_F0
            target[:, 2, :] = FALLBACK_F90
            target_la = np.full(t, 2.0 * math.log(FALLBACK_ROUGHNESS))
        else:
            theta = state.theta.copy()
            log_alpha = state.log_alpha.copy()
            if self.lobe_penalty > 0:  # look-alikes without a supported lobe lend none
                flat = self._unsupported_lobes(prob, state.data)
                theta[flat, 0, :] = np.maximum(prob.lambert[flat], 0.0) * math.pi
                theta[flat, 1:, :] = 0.0
                log_alpha[flat] = log_grid[-1]
            params = np.concatenate([theta[good].reshape(good.size, 9), log_alpha[good, None]], 1)
            k = min(int(self.prior_neighbours), good.size)
            _, nn = cKDTree(feat[good]).query(feat, k=k)
            med = np.median(params[np.asarray(nn).reshape(t, k)], axis=1)  # (T, 10)
            empty = prob.wsum <= 0
            if empty.any():
                med[empty] = np.median(params, axis=0)
            target = np.ascontiguousarray(med[:, :9].reshape(t, 3, 3))
            target_la = med[:, 9]
        mean_w = prob.mean_w
        lam = float(self.prior_weight) * mean_w * borrow
        glob_e = prob.total_yy / max(prob.total_w, 1e-300)
        has = prob.wsum > 0
        energy = np.where(has, prob.yy.sum(1) / np.where(has, prob.wsum, 1.0), glob_e)
        self.prior_roughness_ = np.exp(0.5 * target_la)
        return _Prior(lam, mean_w, prob.wsum, energy, target, target_la, log_grid, m_table)

    def _refine(self, prob: _Problem, state: _State, log_grid: F64, prior: _Prior | None) -> None:
        """Safeguarded parabolic search in ln α on each interior texel's grid bracket."""
        g = log_grid.size
        gi = state.g
        ar = np.arange(prob.n_texels)
        active = (gi > 0) & (gi < g - 1) & ((prob.wsum > 0) | self.borrowed_)
        gl = np.clip(gi - 1, 0, g - 1)
        gr = np.clip(gi + 1, 0, g - 1)
        u0, u1, u2 = log_grid[gl], state.log_alpha.copy(), log_grid[gr]
        f0, f1, f2 = state.f_all[gl, ar], state.f.copy(), state.f_all[gr, ar]
        tol = float(self.tol)
        for _ in range(int(self.max_iter)):
            active &= (u2 - u0) > tol
            if not active.any():
                break
            num = (u1 - u0) ** 2 * (f1 - f2) - (u1 - u2) ** 2 * (f1 - f0)
            den = (u1 - u0) * (f1 - f2) - (u1 - u2) * (f1 - f0)
            with np.errstate(divide="ignore", invalid="ignore"):
                uv = u1 - 0.5 * num / den
            width = u2 - u0
            bad = ~np.isfinite(uv) | (uv <= u0) | (uv >= u2) | (np.abs(uv - u1) < 0.01 * width)
            right = (u2 - u1) > (u1 - u0)
            golden = np.where(right, u1 + GOLDEN * (u2 - u1), u1 - GOLDEN * (u1 - u0))
            uv = np.where(active & bad, golden, np.where(active, uv, u1))
            th, fv, dv, _ = self._solve_at(prob, uv, prior, active)
            self.n_iter_ += 1
            better = active & (fv < f1)
            worse = active & ~better
            up = uv > u1
            # better: the new point is the centre, the old centre bounds one side;
            # worse: the new point bounds its side
            nu0 = np.where(better & up, u1, np.where(worse & ~up, uv, u0))
            nf0 = np.where(better & up, f1, np.where(worse & ~up, fv, f0))
            nu2 = np.where(better & ~up, u1, np.where(worse & up, uv, u2))
            nf2 = np.where(better & ~up, f1, np.where(worse & up, fv, f2))
            u1 = np.where(better, uv, u1)
            f1 = np.where(better, fv, f1)
            u0, f0, u2, f2 = nu0, nf0, nu2, nf2
            state.theta[better] = th[better]
            state.data = np.where(better, dv, state.data)
            state.log_alpha = u1
            state.f = f1
            self._set_state(state)
            self._report(prob, "refine", extra={"active": int(active.sum())})

    # ------------------------------------------------------------------ reporting

    def _report(
        self,
        prob: _Problem,
        stage: str,
        *,
        extra: dict[str, Any] | None = None,
        force: bool = False,
    ) -> None:
        """One history entry (training error of the current state) and the callback."""
        loss = float(max(self._data.sum(), 0.0))
        info: dict[str, Any] = {
            "stage": stage,
            "ser": loss / prob.total_yy if prob.total_yy > 0 else 0.0,
            "rms": float(np.sqrt(loss / max(3.0 * prob.total_w, 1e-300))),
            "seconds": time.perf_counter() - self._t_last,
        }
        if extra:
            info.update(extra)
        if self._eval_set is not None and len(self._eval_set):
            ev = self._eval_set
            pred = self.predict(ev.texel, ev.wi, ev.wo)
            w = ev.weight[:, None]
            info["eval_ser"] = metrics.ser(pred, ev.value, w)
            info["eval_rms"] = metrics.rms(pred, ev.value, w)
        self._iteration += 1
        info["iteration"] = self._iteration
        self.history_.append(info)
        self._t_last = time.perf_counter()
        if self._callback is None:
            return
        shown = dict(info)
        if stage not in _SEARCH_STAGES:  # an iterate a caller can keep (not a grid value)
            shown["snapshot"] = self.to_arrays
        if self._callback(self._iteration, shown) and not force:
            raise _Stop

    def _fit_residual(self, samples: Samples, n_texels: int, prob: _Problem,
                      backend: str | None, threads: int | None) -> None:
        base = self._predict_base(samples.texel, samples.wi, samples.wo, brdf=False)
        wi, wo = self._local(samples.texel, samples.wi, samples.wo)
        res = Samples.from_arrays(samples.texel, wi, wo, samples.value - base, samples.weight)
        ev = self._eval_set
        ev_res = None
        if ev is not None and len(ev):
            ev_base = self._predict_base(ev.texel, ev.wi, ev.wo, brdf=False)
            ewi, ewo = self._local(ev.texel, ev.wi, ev.wo)
            ev_res = Samples.from_arrays(ev.texel, ewi, ewo, ev.value - ev_base, ev.weight)
        # the residual's SER is relative to its own power: rescale to the value's
        w = samples.weight.astype(np.float64)
        res_power = float((w[:, None] * (res.value.astype(np.float64) ** 2)).sum())
        scale = res_power / prob.total_yy if prob.total_yy > 0 else 0.0
        ev_scale = 0.0
        if ev is not None and ev_res is not None:
            ew = ev.weight.astype(np.float64)[:, None]
            p_ev = float((ew * ev.value.astype(np.float64) ** 2).sum())
            r_ev = float((ew * ev_res.value.astype(np.float64) ** 2).sum())
            ev_scale = r_ev / p_ev if p_ev > 0 else 0.0
        outer = self._callback

        def relay(_: int, info: dict[str, Any]) -> Any:
            entry: dict[str, Any] = {
                "stage": "residual",
                "ser": float(info["ser"]) * scale,
                "rms": float(info["rms"]),
                "seconds": float(info["seconds"]),
            }
            if "eval_ser" in info:
                entry["eval_ser"] = float(info["eval_ser"]) * ev_scale
                entry["eval_rms"] = float(info["eval_rms"])
            self._iteration += 1
            entry["iteration"] = self._iteration
            self.history_.append(entry)
            shown = dict(entry)
            if "snapshot" in info:
                shown["snapshot"] = partial(self._with_residual, info["snapshot"])
            if outer is not None and outer(self._iteration, shown):
                self.stopped_ = True
                return True
            return False

        ssf = self._residual_model()
        ssf.fit(res, n_texels, callback=relay, eval_set=ev_res, backend=backend, threads=threads)
        self.residual_ = ssf

    def _with_residual(self, residual: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """The material with the residual SSF's current sweep (``residual()``, its
        ``to_arrays``), during the residual fit."""
        out = self.to_arrays()
        res = residual()
        out["meta"]["residual"] = res.pop("meta")
        out.update({f"residual/{key}": arr for key, arr in res.items()})
        return out

    # ------------------------------------------------------------------ predict

    def _check_fitted(self) -> None:
        if not hasattr(self, "roughness_"):
            raise NotFittedError("Microfacet is not fitted; call fit() or from_arrays() first")

    @property
    def alpha_(self) -> F64:
        """GGX width α = roughness² (T,)."""
        self._check_fitted()
        return np.asarray(self.roughness_**2)

    def _texels(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike) -> I64:
        t = np.asarray(texel, dtype=np.int64).reshape(-1)
        n_i = np.asarray(wi).reshape(-1, 3).shape[0]
        n_o = np.asarray(wo).reshape(-1, 3).shape[0]
        if not (t.shape[0] == n_i == n_o):
            raise ValueError(f"texel, wi, wo lengths differ: {t.shape[0]}, {n_i}, {n_o}")
        if t.size and (t.min() < 0 or t.max() >= self.roughness_.shape[0]):
            raise ValueError(f"texel index out of range [0, {self.roughness_.shape[0]})")
        return t

    def _local(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike
               ) -> tuple[NDArray[Any], NDArray[Any]]:
        """``(wi, wo)`` in the texels' refined frames (as given without refined normals)."""
        frames = getattr(self, "_frames", None)
        if frames is None:
            return np.asarray(wi), np.asarray(wo)
        return rotate(texel, frames, wi), rotate(texel, frames, wo)

    def _geometry(self, texel: I64, wi: ArrayLike, wo: ArrayLike) -> F64:
        """:func:`geometry` in the texels' refined frames."""
        return framed_geometry(texel, getattr(self, "_frames", None), wi, wo)

    def _predict_base(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike, brdf: bool) -> F64:
        self._check_fitted()
        t = self._texels(texel, wi, wo)
        out = np.empty((t.shape[0], 3))
        block = 1 << 18
        for start in range(0, t.shape[0], block):
            sl = slice(start, start + block)
            tt = t[sl]
            geo = self._geometry(tt, np.asarray(wi).reshape(-1, 3)[sl],
                                 np.asarray(wo).reshape(-1, 3)[sl])
            x = brdf_basis(geo, self.roughness_[tt] ** 2)
            if not brdf:
                x *= geo[:, :1]
            out[sl] = (
                x[:, :1] * self.diffuse_[tt]
                + x[:, 1:2] * self.specular_[tt]
                + x[:, 2:3] * self.edge_[tt]
            )
        return out

    def predict_brdf(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike) -> F64:
        """Model BRDF ρ (N, 3), ≥ 0 (base + residual clamped at 0)."""
        base = self._predict_base(texel, wi, wo, brdf=True)
        if self.residual_ is None:
            return base
        t = self._texels(texel, wi, wo)
        res = self.residual_.predict_brdf(t, *self._local(t, wi, wo))
        geo = self._geometry(t, wi, wo)
        res = np.where(geo[:, :1] > 0, res, 0.0)
        return np.asarray(np.maximum(base + res, 0.0))

    def predict(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike) -> F64:
        """Model value ``cos θi · ρ`` (N, 3): the same quantity as ``Samples.value``."""
        if getattr(self, "residual_", None) is None:
            return self._predict_base(texel, wi, wo, brdf=False)
        rho = self.predict_brdf(texel, wi, wo)
        return np.asarray(rho * self._geometry(self._texels(texel, wi, wo), wi, wo)[:, :1])

    # ------------------------------------------------------------------ storage

    @property
    def nbytes(self) -> int:
        """Bytes of the material arrays (the four maps, plus the residual SSF's)."""
        self._check_fitted()
        n = (
            self.diffuse_.nbytes
            + self.specular_.nbytes
            + self.edge_.nbytes
            + self.roughness_.nbytes
        )
        if self.residual_ is not None:
            n += self.residual_.nbytes
        normal = getattr(self, "normal_", None)
        if normal is not None:
            n += normal.nbytes
        return int(n)

    def to_arrays(self) -> dict[str, Any]:
        """The material: ``diffuse``, ``specular`` (F0), ``edge`` (F90) (T, 3),
        ``roughness`` (T,) (α = roughness²), with refined normals ``normal`` (T, 3) (each
        texel's normal in its own local frame; version 2), the residual SSF's arrays prefixed
        ``residual/`` (in the refined frames), and a JSON-able ``meta``."""
        self._check_fitted()
        normal = getattr(self, "normal_", None)
        meta: dict[str, Any] = {
            "format": FORMAT,
            "version": FORMAT_VERSION if normal is not None else FORMAT_VERSION_PLAIN,
            "model": "microfacet",
            "lobe": "ggx isotropic, height-correlated Smith G2, Schlick Fresnel F0/F90",
            "roughness": "alpha = roughness**2",
            "value": "cos(theta_i) * brdf",
            "n_texels": int(self.roughness_.shape[0]),
            "params": self.get_params(),
            "n_iter": int(getattr(self, "n_iter_", 0)),
        }
        out: dict[str, Any] = {
            "diffuse": self.diffuse_.copy(),
            "specular": self.specular_.copy(),
            "edge": self.edge_.copy(),
            "roughness": self.roughness_.copy(),
        }
        if normal is not None:
            out["normal"] = normal.copy()
        if self.residual_ is not None:
            res = self.residual_.to_arrays()
            meta["residual"] = res.pop("meta")
            for key, arr in res.items():
                out[f"residual/{key}"] = arr
        out["meta"] = meta
        return out

    @classmethod
    def from_arrays(
        cls, arrays: dict[str, Any], params: dict[str, Any] | None = None
    ) -> Microfacet:
        """Rebuild from ``to_arrays``; ``params`` (hyper-parameters) override the stored ones."""
        meta = arrays["meta"]
        if meta.get("format") != FORMAT or int(meta.get("version", -1)) > FORMAT_VERSION:
            raise ValueError(f"not a {FORMAT} v{FORMAT_VERSION} material: {meta.get('format')!r}")
        stored = dict(meta.get("params", {}))
        if params:
            stored.update(params)
        if "roughness_range" in stored:
            stored["roughness_range"] = tuple(stored["roughness_range"])
        model = cls(**stored)
        model.diffuse_ = np.array(arrays["diffuse"], dtype=np.float64)
        model.specular_ = np.array(arrays["specular"], dtype=np.float64)
        model.edge_ = np.array(arrays["edge"], dtype=np.float64)
        model.roughness_ = np.array(arrays["roughness"], dtype=np.float64)
        model.normal_, model._frames = None, None
        if "normal" in arrays:
            model.normal_ = np.ascontiguousarray(np.array(arrays["normal"], dtype=np.float64))
            if model.normal_.shape != (model.roughness_.shape[0], 3):
                raise ValueError(f"normal must be ({model.roughness_.shape[0]}, 3), got "
                                 f"{model.normal_.shape}")
            model._frames = normal_frames(model.normal_)
        model.n_iter_ = int(meta.get("n_iter", 0))
        model.history_ = []
        model.residual_ = None
        if "residual" in meta:
            sub = {k[len("residual/") :]: v for k, v in arrays.items() if k.startswith("residual/")}
            sub["meta"] = meta["residual"]
            model.residual_ = SSF.from_arrays(sub, None)
        return model
