"""Completion that uses reflectance smoothness in the half/difference parameterisation.

Low rank alone cannot extrapolate in angle: with every (view, light) pair at a
grazing angle missing, whole rows of the view and light factors are unknown.
Reflectance, however, is nearly a smooth function of the half-vector angle
``θh`` and the difference angle ``θd`` (Rusinkiewicz 1998; ALGORITHMS.md §1),
and grazing configurations map into the part of the ``(θh, θd)`` domain that
non-grazing pairs cover. This model is the dense-tensor cousin of the SSF:

    X[v, l, p] ≈ c(v, l) · Σ_k F_k(θh(v,l), θd(v,l)) · S[p, k]

- ``v``, ``l``: the view and light modes, with unit directions ``wo[v]``,
  ``wi[l]`` in the local frame (normal +z) given as parameters; ``p`` the
  remaining modes (texel, channel) in C order.
- ``c = cos θi`` when ``cosine`` (the tensor holds BRDF × cos θi), else 1.
- ``F_k`` is bilinear on a knot grid over ``(sqrt(θh / 90°), θd / 90°)`` (knots
  dense near θh = 0, where highlights live), values ``Φ`` (``K₁K₂ × C``).
- Objective: ``Σ M ⊙ (X − X̃)² + λ ‖Δ² Φ‖² + μ ‖S‖²`` with squared second
  differences along both grid axes; ``λ`` and ``μ`` are ``smoothness`` times the
  mean diagonal of the respective data terms at the start, then fixed (the
  ridge on ``S`` removes the scale freedom that would let ``Φ`` shrink out of
  its penalty).

ALS: the spatial factor ``S`` by row-wise weighted normal equations (as
weighted CP); the angular values ``Φ`` by ``C`` solves of size ``K₁K₂`` (the
normal equations ``BᵀWB Φ SᵀS + λ LᵀL Φ = BᵀW X S`` decouple in the
eigenbasis of ``SᵀS``)
(exact row weights when the mask removes whole (view, light) pairs, an EM
refill of the missing entries otherwise). Random access costs ``C``
multiply-adds per entry (the ``VL × C`` angular table is derived from ``Φ``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .base import Callback, TensorModel, notify, observed_error
from .budget import DEFAULT_RATIO, Estimate, budget_floats, clip, entries, gib
from .completion import _row_normal_equations, _slicer, normal_equations_peak, slice_mean_fill

Array = NDArray[np.float64]


def half_diff_angles(wi: Array, wo: Array) -> tuple[Array, Array]:
    """``(θh, θd)`` for every (view, light) pair, shape ``(V, L)``; ``wi`` (L×3), ``wo`` (V×3)."""
    wi = wi / np.linalg.norm(wi, axis=1, keepdims=True)
    wo = wo / np.linalg.norm(wo, axis=1, keepdims=True)
    h = wo[:, None, :] + wi[None, :, :]
    h /= np.maximum(np.linalg.norm(h, axis=2, keepdims=True), 1e-12)
    th = np.arccos(np.clip(h[..., 2], -1.0, 1.0))
    td = np.arccos(np.clip(np.einsum("vlk,lk->vl", h, wi), -1.0, 1.0))
    return th, td


def bilinear_matrix(u: Array, t: Array, k1: int, k2: int) -> Array:
    """Dense ``(n, k1·k2)`` bilinear interpolation weights of points in ``[0,1]²``."""
    n = u.size
    W = np.zeros((n, k1 * k2))
    fu = np.clip(u.ravel(), 0, 1) * (k1 - 1)
    ft = np.clip(t.ravel(), 0, 1) * (k2 - 1)
    i0 = np.minimum(fu.astype(int), k1 - 2)
    j0 = np.minimum(ft.astype(int), k2 - 2)
    a = fu - i0
    b = ft - j0
    rows = np.arange(n)
    for di, wu in ((0, 1 - a), (1, a)):
        for dj, wt in ((0, 1 - b), (1, b)):
            np.add.at(W, (rows, (i0 + di) * k2 + j0 + dj), wu * wt)
    return W


def second_difference(k: int) -> Array:
    """``(k−2) × k`` second-difference operator."""
    D = np.zeros((max(k - 2, 0), k))
    for i in range(k - 2):
        D[i, i : i + 3] = (1.0, -2.0, 1.0)
    return D


class HalfDiffCompletion(TensorModel):
    """Smooth half/difference-angle factorisation for (view, light, …) tensors.

    Parameters: ``wo`` (V × 3 view directions), ``wi`` (L × 3 light directions),
    ``view_mode``, ``light_mode``, ``rank`` (components C; None: from ``ratio``),
    ``ratio`` (package size ÷ the tensor's), ``knots`` ([K₁ along θh, K₂ along θd]),
    ``smoothness`` (relative λ), ``cosine`` (model BRDF × cos θi), ``max_iter``, ``tol``,
    ``seed``, ``dtype``.

    Budget: the package holds ``C · (K₁K₂ + P)`` floats (``P``: the entries of one
    (view, light) pair), so ``C = ⌊ratio · V·L·P / (K₁K₂ + P)⌋``, clipped to [1, 32].
    """

    name = "halfdiff"
    _state = ("phi", "spatial")
    handles_missing = True

    def __init__(
        self, wo: list[list[float]] | None = None, wi: list[list[float]] | None = None,
        view_mode: int = 0, light_mode: int = 1, rank: int | None = None,
        ratio: float | None = DEFAULT_RATIO, knots: list[int] | None = None,
        smoothness: float = 1e-3, cosine: bool = True, max_iter: int = 30, tol: float = 1e-6,
        seed: int = 0, dtype: str = "float32",
    ) -> None:
        self.wo = wo
        self.wi = wi
        self.view_mode = view_mode
        self.light_mode = light_mode
        self.rank = rank
        self.ratio = ratio
        self.knots = knots
        self.smoothness = smoothness
        self.cosine = cosine
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.dtype = dtype

    phi_: NDArray[Any]
    spatial_: NDArray[Any]

    @classmethod
    def directions_params(cls, wo: ArrayLike, wi: ArrayLike) -> dict[str, Any]:
        """``wo``/``wi`` from a capture's per-texel local directions (``(V, T, 3)``,
        ``(L, T, 3)``): one frame for the whole sample, their mean over texels."""
        return {"wo": np.asarray(wo).mean(axis=1).tolist(),
                "wi": np.asarray(wi).mean(axis=1).tolist()}

    def _geometry(self, shape: tuple[int, ...]) -> tuple[Array, list[int]]:
        """Angular design ``c · B`` (VL × K₁K₂) and the permutation (view, light, rest)."""
        if self.wo is None or self.wi is None:
            raise ValueError("halfdiff needs the view (wo) and light (wi) directions")
        wo = np.asarray(self.wo, dtype=np.float64)
        wi = np.asarray(self.wi, dtype=np.float64)
        v, li = self.view_mode % len(shape), self.light_mode % len(shape)
        if v == li or wo.shape != (shape[v], 3) or wi.shape != (shape[li], 3):
            raise ValueError(f"wo must be ({shape[v]}, 3) and wi ({shape[li]}, 3) for modes {v}, {li}")
        k1, k2 = self.knots if self.knots is not None else (12, 10)
        th, td = half_diff_angles(wi, wo)
        B = bilinear_matrix(np.sqrt(th / (np.pi / 2)), td / (np.pi / 2), k1, k2)
        if self.cosine:
            cos_i = np.clip(wi[:, 2] / np.linalg.norm(wi, axis=1), 0.0, None)
            B *= np.broadcast_to(cos_i[None, :], th.shape).reshape(-1, 1)
        rest = [m for m in range(len(shape)) if m not in (v, li)]
        return B, [v, li, *rest]

    def _knot_count(self) -> int:
        k1, k2 = self.knots if self.knots is not None else (12, 10)
        return int(k1) * int(k2)

    def resolved_rank(self, shape: tuple[int, ...]) -> int:
        """The components ``fit`` uses on ``shape``: ``rank``, else from the budget."""
        if self.rank is not None:
            if self.rank < 1:
                raise ValueError(f"rank must be positive, got {self.rank}")
            return int(self.rank)
        if self.ratio is None:
            raise ValueError("halfdiff needs a rank or a ratio")
        v, li = self.view_mode % len(shape), self.light_mode % len(shape)
        P = entries(shape) // (shape[v] * shape[li])
        return clip(budget_floats(shape, self.ratio) / (self._knot_count() + P), 1, 32)

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        C = self.resolved_rank(shape)
        v, li = self.view_mode % len(shape), self.light_mode % len(shape)
        E, VL = entries(shape), shape[v] * shape[li]
        P, K = E // VL, self._knot_count()
        ne = normal_equations_peak((P, VL), [C, C])
        gram = min(VL, P) ** 2
        peak = self._input_bytes(shape) + 8 * (12 * E + 2 * gram + VL * K + 4 * K * K) + ne
        return Estimate(peak, self._package(C * (K + P), shape),
                        f"{C} components of {K} knots and {P} spatial entries; peak "
                        f"{gib(peak)}: 13 float64 copies of the {E}-entry tensor and "
                        f"{gib(ne)} of row normal equations")

    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        B, perm = self._geometry(X.shape)
        k1, k2 = self.knots if self.knots is not None else (12, 10)
        K = k1 * k2
        C = self.resolved_rank(X.shape)
        Xm = X.transpose(perm).reshape(B.shape[0], -1)  # (VL, P)
        M = np.ones(Xm.shape, bool) if mask is None else mask.transpose(perm).reshape(Xm.shape)
        row_const = bool(np.all(M.all(axis=1) | ~M.any(axis=1)))
        rw = M[:, 0].astype(np.float64) if row_const else np.ones(Xm.shape[0])
        W = M.astype(np.float64)
        L = np.vstack([np.kron(second_difference(k1), np.eye(k2)), np.kron(np.eye(k1), second_difference(k2))])
        LtL = L.T @ L
        # initial spatial factor: leading right singular vectors of the mean-filled matrix
        Xf = slice_mean_fill(Xm, M, [1])
        _, _, Vt = np.linalg.svd(Xf[M.any(axis=1)], full_matrices=False)
        S = Vt[:C].T.copy()
        if S.shape[1] < C:
            S = np.hstack([S, np.random.default_rng(self.seed).standard_normal((S.shape[0], C - S.shape[1]))])
        BtWB = B.T @ (rw[:, None] * B)
        errors: list[float] = []
        Phi = np.zeros((K, C))
        for it in range(self.max_iter):
            # angular values Φ (vec in C order: index k*C + c), exact row weights or EM refill
            # the system Φ ↦ BᵀWB Φ H + λ LᵀL Φ decouples in the eigenbasis of H = SᵀS
            lam_h, Q = np.linalg.eigh(S.T @ S)
            if it == 0:  # fixed penalties, so the sweeps descend one objective
                lam = self.smoothness * float(np.trace(BtWB)) / K * float(lam_h.mean())
            rhs = (B.T @ (rw[:, None] * Xf) @ S) @ Q
            eps = 1e-12 * float(np.trace(BtWB)) / K * max(float(lam_h.max()), 1e-300)
            Psi = np.stack(
                [np.linalg.solve(lh * BtWB + lam * LtL + eps * np.eye(K), rhs[:, c]) for c, lh in enumerate(lam_h)],
                axis=1,
            )
            Phi = Psi @ Q.T
            # spatial factor S, row-wise weighted normal equations over the observed entries
            Ang = B @ Phi  # (VL, C)
            Ab, b = _row_normal_equations(
                np.ascontiguousarray(Xm.T * W.T), np.ascontiguousarray(W.T), _slicer(Ang), C
            )
            if it == 0:
                mu = self.smoothness * float(np.trace(Ab, axis1=1, axis2=2).mean()) / C
            S = np.linalg.solve(Ab + mu * np.eye(C), b[:, :, None])[:, :, 0]
            Xh = Ang @ S.T
            if not row_const:
                Xf = np.where(M, Xm, Xh)
            errors.append(observed_error(Xm, Xh, M))
            if notify(callback, it, error=errors[-1], state={"phi": Phi, "spatial": S}):
                break
            if len(errors) > 1 and abs(errors[-2] - errors[-1]) < self.tol * max(errors[-2], 1e-300):
                break
        self.phi_, self.spatial_, self.errors_ = Phi, S, errors

    def _loaded(self) -> None:
        B, self._perm = self._geometry(self.shape_)
        self._angular = (B @ self.phi_.astype(np.float64)).astype(self.compute_dtype)

    def _decompress(self) -> NDArray[Any]:
        Y = self._angular @ self.spatial_.astype(self.compute_dtype).T
        return Y.reshape([self.shape_[m] for m in self._perm]).transpose(np.argsort(self._perm))

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        perm = self._perm
        q = idx[perm[0]] * self.shape_[perm[1]] + idx[perm[1]]
        rest = perm[2:]
        p = np.ravel_multi_index([idx[m] for m in rest], [self.shape_[m] for m in rest]) if rest else np.zeros_like(q)
        return np.einsum("nc,nc->n", self._angular[q], self.spatial_.astype(self.compute_dtype)[p])
