"""Non-local spatial term: low-rank appearance affinity and its CG solve.

AppProp (An & Pellacini 2008): ``W_{tt'} = exp(−‖φ_t − φ_t'‖² / σ²)`` between
texel features ``φ`` (here each texel's Lambertian albedo from the first pass
over the samples, so ``W`` is fixed during a fit). With ``m`` landmark texels
``M`` (Nyström), ``W ≈ C W_MM⁺ Cᵀ = B Bᵀ`` where ``C = W[:, M]`` (T × m) and
``B = C V Λ^{-1/2}`` from the eigenpairs of ``W_MM`` (eigenvalues below
1e-8 · max dropped). ``σ²`` is the median over texels of the squared feature
distance to their k-th nearest landmark, k = max(2, m // 10) (a texel's
neighbourhood spans about a tenth of the landmarks). ``W`` is scaled so that the mean
degree ``d = B(Bᵀ1)`` is 1, and the term enters as the graph Laplacian
``L = diag(d) − B Bᵀ``, applied in O(T·m) and never formed.

The spatial update with the term solves, for the three channels at once,

    (H + λ L ⊗ I_C) S = R,    λ = λ_s · mean_t trace(H_t) / C,

so ``λ_s`` is relative to the average data curvature of a texel: with
``λ_s = 1`` a texel's appearance neighbours pull as hard as its own samples on
average. The solve is preconditioned conjugate gradients (block-Jacobi:
``(H_t + λ d_t I)⁻¹`` per texel), warm-started from the current coefficients.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class LowRankAffinity:
    """``W ≈ B Bᵀ`` with degrees ``d``; ``laplacian(x) = d·x − B(Bᵀx)``."""

    basis: F64  # (T, r)
    degree: F64  # (T,)
    landmarks: NDArray[np.int64]  # (m,)
    sigma2: float

    def laplacian(self, x: F64) -> F64:
        """``L x`` for x of shape (T, ...)."""
        flat = x.reshape(x.shape[0], -1)
        out = self.degree[:, None] * flat - self.basis @ (self.basis.T @ flat)
        return out.reshape(x.shape)


def _sqdist(a: F64, b: F64) -> F64:
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d, 0.0)


def nystrom_affinity(
    features: F64, landmarks: int, rng: np.random.Generator, *, candidates: NDArray[np.int64] | None = None
) -> LowRankAffinity:
    """Low-rank affinity of texel ``features`` (T, F) from ``landmarks`` sampled texels."""
    t = features.shape[0]
    pool = np.arange(t) if candidates is None else candidates
    m = int(min(landmarks, pool.shape[0]))
    if m < 2:
        raise ValueError("the spatial term needs at least 2 texels with samples")
    marks = np.sort(rng.choice(pool, size=m, replace=False)).astype(np.int64)
    dist = _sqdist(features, features[marks])  # (T, m)
    kth = max(2, m // 10)
    near = np.partition(dist, kth, axis=1)[:, kth]  # kth nearest other landmark
    sigma2 = float(np.median(near[pool]))
    if not sigma2 > 0:
        sigma2 = float(dist.mean()) or 1.0
    cmat = np.exp(-dist / sigma2)
    evals, evecs = np.linalg.eigh(cmat[marks])
    keep = evals > 1e-8 * evals.max()
    basis = cmat @ (evecs[:, keep] / np.sqrt(evals[keep]))
    degree = basis @ (basis.T @ np.ones(t))
    mean_degree = float(degree[pool].mean())
    basis /= np.sqrt(mean_degree)
    degree /= mean_degree
    return LowRankAffinity(basis=basis, degree=degree, landmarks=marks, sigma2=sigma2)


def solve_spatial_cg(
    gram: F64,
    rhs: F64,
    affinity: LowRankAffinity,
    lambda_spatial: float,
    x0: F64,
    *,
    ridge: float = 1e-6,
    tol: float = 1e-8,
    max_iter: int = 200,
) -> tuple[F64, int]:
    """Solve ``(H + λ L) S = R`` by block-Jacobi PCG; returns ``(S, iterations)``.

    ``gram`` (T, C, C), ``rhs`` and ``x0`` (T, C, 3). The three channels are
    three right-hand sides of one operator, iterated together.
    """
    t, c, _ = gram.shape
    lam = lambda_spatial * float(np.trace(gram, axis1=1, axis2=2).mean()) / c
    eps = ridge * np.trace(gram, axis1=1, axis2=2) / c + 1e-30
    diag = gram + (lam * affinity.degree + eps)[:, None, None] * np.eye(c)
    precond = np.linalg.inv(diag)

    def apply(x: F64) -> F64:
        out = np.matmul(gram, x) + eps[:, None, None] * x
        return out + lam * affinity.laplacian(x)

    x = x0.copy()
    r = rhs - apply(x)
    z = np.matmul(precond, r)
    p = z.copy()
    rz = (r * z).sum(axis=(0, 1))
    norm_b = np.sqrt((rhs * rhs).sum(axis=(0, 1)))
    norm_b[norm_b == 0] = 1.0
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        ap = apply(p)
        pap = (p * ap).sum(axis=(0, 1))
        alpha = np.where(pap > 0, rz / np.where(pap > 0, pap, 1.0), 0.0)
        x += alpha * p
        r -= alpha * ap
        if np.all(np.sqrt((r * r).sum(axis=(0, 1))) <= tol * norm_b) or not np.all(pap > 0):
            break
        z = np.matmul(precond, r)
        rz_new = (r * z).sum(axis=(0, 1))
        beta = rz_new / np.where(rz > 0, rz, 1.0)
        p = z + beta * p
        rz = rz_new
    return x, it
