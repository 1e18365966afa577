"""Dense models between the captured directions (docs/material-format.md, "Dense models
between captured directions").

A dense model approximates ``X[v, l, t, c]`` (view, light, texel, channel; the capture's
``cos θi · ρ``) at the captured (view, light) pairs only. A viewer needs a value at any
(ωi, ωo) in a texel's local frame, so the model is rewritten in two steps:

1. **Terms.** ``X̂[(v,l), (t,c)] = Σ_k B[(v,l), k] · C[k, t, c]`` from the model's own
   factors (:func:`model_terms`): PCA (texel rows) directly, ``B`` its components and mean
   per channel, ``C`` its scores; CP ``B[(v,l), r] = A_v[v,r] A_l[l,r]``, ``C[r,t,c] =
   λ_r A_t[t,r] A_c[c,r]``; Tucker ``B = U_v ⊗ U_l``, ``C`` the core contracted with the
   texel and channel factors; any other model (or layout) by the SVD of its reconstruction.
   :func:`compress` then keeps the ``K ≤ max_terms`` leading terms (``B`` orthonormal
   columns, leading terms first) and reports the relative error it dropped.
2. **Angular refit** (:func:`refit`). Each ``B[:, k]`` becomes a smooth function ``f_k`` of
   the half/difference angles ``(θh, θd, φd)`` of :mod:`fitting.ssf.angles`, with the SSF's
   warps and knot layout (θh sqrt-warped, θd linear, φd π-periodic) but one joint
   trilinear table per term instead of a product of 1D factors. ``f_k`` minimises
   ``Σ_{t,v,l} w e_kt (cos θi f_k(a(t,v,l)) − B[(v,l),k])² + λ_k ‖Δ² f_k‖²`` over the
   training entries (``w`` the mask, ``e_kt = Σ_c C[k,t,c]²`` how much texel ``t`` uses
   term ``k``; texel ``t``'s own local directions for (v, l); second differences along each
   axis, periodic along φd, fill the cells no entry reaches). Then each texel's
   coefficients are refitted to the model's reconstruction at its training entries with
   the new angular basis (ridge towards the model's own ``C``), which absorbs what the
   texel-shared ``B`` cannot express of a texel whose directions differ from the others'.

The material: ``value(t, ωi, ωo) = cos θi · Σ_k f_k(θh, θd, φd) · S[t, k, c]`` — the
same ``value`` convention as the SSF (the tensor holds BRDF × cos θi).

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from fitting.ssf.angles import Axis, half_difference, make_axes
from fitting.ssf.schema import ArraySpec

from .completion import EM

FORMAT = "matacq.directional"
VERSION = 1
#: (θh, θd, φd) knots: the SSF's layout, coarser (a dense capture has few (v, l) pairs)
DEFAULT_KNOTS = (12, 8, 6)
#: terms kept: more overfit a texel's few observed pairs (tiny dome: held-out SER 0.95 with
#: 16, 0.75 with 4; planar: 2.1 with 16, 0.37 with 4)
MAX_TERMS = 4
PREFIX = "directional/"

Array = NDArray[np.float64]

#: The arrays the directional part of a dense model's package holds (docs/material-format.md,
#: "Dense models between captured directions"); ``K`` terms, ``K_<axis>`` knots.
PACKAGE_SCHEMA: dict[str, ArraySpec] = {
    PREFIX + "table": ArraySpec(
        ("K", "K_theta_h", "K_theta_d", "K_phi_d"), "float32",
        "f_k at each knot (θh, θd, φd): term k's angular function, leading terms first"),
    PREFIX + "coefficients": ArraySpec(
        ("T", "K", 3), "float32",
        "S[t, k, c]: weight of term k in channel c (linear sRGB) at texel t"),
}

#: Keys of its metadata (``header.meta.directional``).
META_KEYS = ("format", "version", "parameterisation", "axes", "n_texels", "terms", "value",
             "source_terms", "truncation_error", "smoothness", "flat_phi_d", "ridge", "sweeps")


# =============================================================================== terms

@dataclass(frozen=True)
class Terms:
    """``X̂[(v,l), (t,c)] = Σ_k B[(v,l), k] C[k, t, c]`` of a ``(V, L, T, 3)`` tensor."""

    B: Array  # (V·L, K)
    C: Array  # (K, T, 3)
    shape: tuple[int, int, int, int]

    @property
    def K(self) -> int:
        return int(self.B.shape[1])

    def tensor(self) -> Array:
        """The reconstruction ``X̂`` (V, L, T, 3)."""
        return (self.B @ self.C.reshape(self.K, -1)).reshape(self.shape)

    def gram(self) -> Array:
        """``C Cᵀ`` over ``(t, c)``: (K, K)."""
        C = self.C.reshape(self.K, -1)
        return np.asarray(C @ C.T)

    def combine(self, M: Array) -> Array:
        """``Σ_k M[j, k] C[k, t, c]``: (rows of M, T, 3)."""
        return np.asarray(M @ self.C.reshape(self.K, -1)).reshape(-1, *self.shape[2:])


@dataclass(frozen=True)
class ChannelTerms:
    """:class:`Terms` whose ``C`` is the same per channel, diagonal in it (a PCA with texel
    rows, :func:`pca_terms`): ``C[(c', r), t, c] = U[t, r] δ(c, c')``, ``B``'s columns in
    that ``(c', r)`` order. Held as ``U`` (T, R): ``C`` itself would be ``3 K T`` floats
    (medium dome: 2.8 GB, and ``C Cᵀ`` over it 55 s), its Gram is ``I₃ ⊗ UᵀU``."""

    B: Array  # (V·L, nc·R)
    U: Array  # (T, R)
    shape: tuple[int, int, int, int]

    @property
    def K(self) -> int:
        return int(self.B.shape[1])

    @property
    def C(self) -> Array:
        """The explicit ``C`` (K, T, 3) (what :class:`Terms` holds)."""
        nc, (T, R) = self.shape[3], self.U.shape
        C = np.zeros((nc, R, T, nc))
        for c in range(nc):
            C[c, :, :, c] = self.U.T
        return C.reshape(nc * R, T, nc)

    def tensor(self) -> Array:
        """The reconstruction ``X̂`` (V, L, T, 3)."""
        return Terms(self.B, self.C, self.shape).tensor()

    def gram(self) -> Array:
        """``C Cᵀ = I_nc ⊗ UᵀU``."""
        return np.asarray(np.kron(np.eye(self.shape[3]), self.U.T @ self.U), np.float64)

    def combine(self, M: Array) -> Array:
        """``Σ_k M[j, k] C[k, t, c]`` = ``M[:, (c, ·)] Uᵀ`` per channel."""
        nc, (T, R) = self.shape[3], self.U.shape
        out = np.empty((M.shape[0], T, nc))
        for c in range(nc):
            out[:, :, c] = M[:, c * R:(c + 1) * R] @ self.U.T
        return out


def _shape4(shape: Any) -> tuple[int, int, int, int]:
    s = tuple(int(x) for x in shape)
    if len(s) != 4:
        raise ValueError(f"a dense model of X[view, light, texel, channel] has 4 modes, got {s}")
    return s[0], s[1], s[2], s[3]


def tensor_terms(X: NDArray[Any]) -> Terms:
    """Exact terms of any ``(V, L, T, c)`` tensor: the SVD of its ``(V·L, T·c)`` unfolding
    (through the ``V·L`` Gram matrix), leading terms first."""
    shape = _shape4(X.shape)
    M = np.asarray(X, dtype=np.float64).reshape(shape[0] * shape[1], -1)
    w, W = np.linalg.eigh(M @ M.T)
    order = np.argsort(w)[::-1]
    W = W[:, order]
    return Terms(W, (W.T @ M).reshape(-1, shape[2], shape[3]), shape)


def pca_terms(model: Any) -> Terms | ChannelTerms:
    """A PCA whose rows are the texels: ``A[t, (v,l,c)] = μ + U Vᵀ``. Per channel ``c'``
    and component ``r`` (the mean as component ``R``): ``B[(v,l), (c', r)] = V'[(v,l,c'), r]``,
    ``C[(c', r), t, c] = U'[t, r] δ(c, c')``, so ``K = 3 (R + 1)`` (held as ``U'``:
    :class:`ChannelTerms`)."""
    shape = _shape4(model.shape_)
    rows, cols = model._layout(shape)
    if rows != [2] or cols != [0, 1, 3]:
        return tensor_terms(model.decompress())
    V, L, T, nc = shape
    U = np.asarray(model.scores_, np.float64)
    Vc = np.asarray(model.components_, np.float64)
    mu = np.asarray(model.mean_, np.float64)
    Up = np.hstack([U, np.ones((T, 1))])  # (T, R+1)
    Vp = np.hstack([Vc, mu[:, None]]).reshape(V * L, nc, -1)  # (VL, c', R+1)
    R1 = Up.shape[1]
    return ChannelTerms(Vp.reshape(V * L, nc * R1), Up, shape)


def cp_terms(model: Any) -> Terms:
    """CP: ``B[(v,l), r] = A_v[v,r] A_l[l,r]``, ``C[r,t,c] = λ_r A_t[t,r] A_c[c,r]``."""
    shape = _shape4(model.shape_)
    Av, Al, At, Ac = (np.asarray(U, np.float64) for U in model.factors_)
    lam = np.asarray(model.weights_, np.float64)
    B = (Av[:, None, :] * Al[None, :, :]).reshape(shape[0] * shape[1], -1)
    C = np.einsum("r,tr,cr->rtc", lam, At, Ac)
    return Terms(B, C, shape)


def tucker_terms(model: Any) -> Terms:
    """Tucker: ``B[(v,l), (a,b)] = U_v[v,a] U_l[l,b]``,
    ``C[(a,b), t, c] = Σ_pq G[a,b,p,q] U_t[t,p] U_c[c,q]`` (``K = R_v R_l``)."""
    shape = _shape4(model.shape_)
    Uv, Ul, Ut, Uc = (np.asarray(U, np.float64) for U in model.factors_)
    G = np.asarray(model.core_, np.float64)
    B = (Uv[:, None, :, None] * Ul[None, :, None, :]).reshape(shape[0] * shape[1], -1)
    C = np.einsum("abpq,tp,cq->abtc", G, Ut, Uc).reshape(-1, shape[2], shape[3])
    return Terms(B, C, shape)


def model_terms(model: Any) -> Terms | ChannelTerms:
    """The terms of a fitted dense model, from its own factors where it has a known form
    (an EM wrapper: its inner model's), else from its reconstruction."""
    if isinstance(model, EM):
        model = model.model_
    if hasattr(model, "scores_") and hasattr(model, "components_") and hasattr(model, "mean_"):
        return pca_terms(model)
    factors = getattr(model, "factors_", None)
    if isinstance(factors, list) and len(factors) == 4:
        if hasattr(model, "core_"):
            return tucker_terms(model)
        if hasattr(model, "weights_"):
            return cp_terms(model)
    return tensor_terms(model.decompress())


def compress(terms: Terms | ChannelTerms, max_terms: int = MAX_TERMS, rtol: float = 1e-7
             ) -> tuple[Terms, float]:
    """The best ``≤ max_terms``-term approximation of ``terms`` (``B`` orthonormal columns,
    leading terms first; terms below ``rtol`` of the largest singular value dropped too),
    and the relative Frobenius error it leaves. Never forms the tensor: ``B = QR``, then
    the eigenvectors of ``R (C Cᵀ) Rᵀ``."""
    B, shape = terms.B, terms.shape
    Q, R = np.linalg.qr(B)
    S = R @ terms.gram() @ R.T
    w, W = np.linalg.eigh((S + S.T) / 2)
    order = np.argsort(w)[::-1]
    w, W = np.maximum(w[order], 0.0), W[:, order]
    keep = int(min(max_terms, np.sum(np.sqrt(w) > rtol * np.sqrt(max(w[0], 1e-300)))))
    keep = max(keep, 1)
    total = float(w.sum())
    err = float(np.sqrt(w[keep:].sum() / total)) if total > 0 else 0.0
    Wk = W[:, :keep]
    return Terms(Q @ Wk, terms.combine(Wk.T @ R), shape), err


# ======================================================================= angular table

def trilinear(axes: tuple[Axis, ...], angles: tuple[NDArray[Any], ...]
              ) -> tuple[NDArray[np.intp], Array]:
    """Flat table indices ``((ih·K_d) + id)·K_φ + iφ`` and weights, each ``(N, 8)``, of the
    trilinear interpolation (two taps per axis, :meth:`Axis.taps`) at ``angles``."""
    taps = [ax.taps(np.asarray(a, np.float64)) for ax, a in zip(axes, angles, strict=True)]
    sizes = [ax.knots for ax in axes]
    idx, wts = [], []
    for corner in range(8):
        flat = np.zeros(len(taps[0][0]), dtype=np.intp)
        w = np.ones(len(taps[0][0]))
        for d, (lo, hi, al) in enumerate(taps):
            up = (corner >> (2 - d)) & 1
            flat = flat * sizes[d] + (hi if up else lo)
            w = w * (al if up else 1.0 - al)
        idx.append(flat)
        wts.append(w)
    return np.stack(idx, 1), np.stack(wts, 1)


def differences(axes: tuple[Axis, ...], order: int = 2,
                weights: tuple[float, ...] | None = None) -> sp.csr_matrix:
    """First (``order`` 1) or second differences of a table along each axis (wrapping on a
    periodic one), axis ``d``'s rows scaled by ``weights[d]``."""
    sizes = [ax.knots for ax in axes]
    G = int(np.prod(sizes))
    grid = np.arange(G).reshape(sizes)
    stencil = (-1.0, 1.0) if order == 1 else (1.0, -2.0, 1.0)
    blocks = []
    for d, ax in enumerate(axes):
        k = sizes[d]
        starts = range(k) if ax.periodic else range(k - len(stencil) + 1)
        for j in starts:
            cols = [np.take(grid, (j + i) % k, axis=d).ravel() for i in range(len(stencil))]
            n = cols[0].size
            r = np.arange(n)
            wd = 1.0 if weights is None else float(weights[d])
            blocks.append(sp.csr_matrix(
                (np.concatenate([np.full(n, wd * c) for c in stencil]),
                 (np.tile(r, len(stencil)), np.concatenate(cols))), shape=(n, G)))
    return sp.vstack(blocks).tocsr()


def second_differences(axes: tuple[Axis, ...]) -> sp.csr_matrix:
    """Second differences of a table along each axis (wrapping on a periodic one)."""
    return differences(axes, 2)


@dataclass
class DirectionalMaterial:
    """``value(t, ωi, ωo) = cos θi · Σ_k f_k(θh, θd, φd) · S[t, k, c]``: a dense model's
    material at any direction pair (``table`` (K, K_θh, K_θd, K_φd), ``coefficients``
    (T, K, 3))."""

    axes: tuple[Axis, ...]
    table: NDArray[Any]
    coefficients: NDArray[Any]
    info: dict[str, Any]

    @property
    def K(self) -> int:
        return int(self.table.shape[0])

    def angular(self, wi: NDArray[Any], wo: NDArray[Any]) -> tuple[Array, Array]:
        """``f_k`` at local direction pairs ``(N, K)`` and ``cos θi`` ``(N,)``."""
        th, td, pd, cos_i = half_difference(np.asarray(wi, np.float64),
                                            np.asarray(wo, np.float64), False)
        idx, w = trilinear(self.axes, (th, td, pd))
        F = self.table.reshape(self.K, -1).astype(np.float64)
        return np.einsum("nj,knj->nk", w, F[:, idx]), np.asarray(cos_i, np.float64)

    def predict_brdf(self, texel: NDArray[Any], wi: NDArray[Any], wo: NDArray[Any]) -> Array:
        """``Σ_k f_k S[t, k, :]`` at ``(texel, ωi, ωo)`` (local frame), ``(N, 3)``."""
        F, _ = self.angular(wi, wo)
        S = np.asarray(self.coefficients[np.asarray(texel)], np.float64)
        return np.einsum("nk,nkc->nc", F, S)

    def predict(self, texel: NDArray[Any], wi: NDArray[Any], wo: NDArray[Any]) -> Array:
        """The fitted quantity ``cos θi · ρ`` (``Samples.value``), ``(N, 3)``."""
        F, cos_i = self.angular(wi, wo)
        S = np.asarray(self.coefficients[np.asarray(texel)], np.float64)
        return cos_i[:, None] * np.einsum("nk,nkc->nc", F, S)

    def at_entries(self, index: tuple[NDArray[Any], ...], wo: NDArray[Any],
                   wi: NDArray[Any]) -> Array:
        """Values at tensor entries ``(v, l, t)`` (index arrays) with the capture's local
        directions ``wo[view, texel]``, ``wi[light, texel]``: ``(N, 3)``."""
        v, li, t = (np.asarray(i) for i in index[:3])
        return self.predict(t, np.asarray(wi)[li, t], np.asarray(wo)[v, t])

    def meta(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "parameterisation": "isotropic",
                "axes": [{"name": ax.name, "warp": ax.warp, "range": [0.0, ax.hi],
                          "knots": ax.knots} for ax in self.axes],
                "n_texels": int(self.coefficients.shape[0]), "terms": self.K,
                "value": "cos(theta_i) * brdf", **self.info}

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """The package arrays (names of :data:`PACKAGE_SCHEMA`), float32."""
        return {PREFIX + "table": np.ascontiguousarray(self.table, np.float32),
                PREFIX + "coefficients": np.ascontiguousarray(self.coefficients, np.float32)}

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]], meta: dict[str, Any]
                    ) -> DirectionalMaterial:
        if meta.get("format") != FORMAT or int(meta.get("version", 0)) > VERSION:
            raise ValueError(f"not a {FORMAT} version ≤ {VERSION} part: {meta.get('format')!r}")
        axes = make_axes([int(a["knots"]) for a in meta["axes"]], False)
        info = {k: meta[k] for k in META_KEYS[7:] if k in meta}
        return cls(axes, np.asarray(arrays[PREFIX + "table"]),
                   np.asarray(arrays[PREFIX + "coefficients"]), info)


def _entry_angles(axes: tuple[Axis, ...], wo: Array, wi: Array, index: tuple[Any, ...]
                  ) -> tuple[NDArray[np.intp], Array, Array]:
    v, li, t = index
    th, td, pd, cos_i = half_difference(wi[li, t], wo[v, t], False)
    idx, w = trilinear(axes, (th, td, pd))
    return idx, w, np.asarray(cos_i, np.float64)


#: Entries ((view, light, texel) triples) the angular tables are fitted on at most: beyond
#: it, on a seeded subset of whole texels (the tables are shared by every texel; 576 knots per
#: term need far fewer), and every texel's coefficients are then solved in texel chunks of
#: at most this many entries. Bounds the refit's memory: ≈ :data:`REFIT_BYTES` an entry.
MAX_REFIT_ENTRIES = 1 << 20
#: Peak bytes of the refit per entry it works on (its sparse trilinear design, 8 knots an
#: entry, the entry's angles, the model's reconstruction and the sweep's residuals; 36 × 16 ×
#: 500 × 3 measured ≈ 660 B a (view, light, texel) entry by tracemalloc), rounded up.
REFIT_BYTES = 1024


def refit_peak_bytes(shape: tuple[int, ...], terms: int = MAX_TERMS) -> int:
    """An upper bound of what :func:`refit` holds on a ``(V, L, T, 3)`` tensor: its working
    set on at most :data:`MAX_REFIT_ENTRIES` entries, the boolean visibility of every
    entry, and per texel the coefficients (three float64 copies)."""
    V, L, T, nc = _shape4(shape)
    return int(REFIT_BYTES * min(V * L * T, MAX_REFIT_ENTRIES) + 2 * V * L * T
               + 3 * 8 * T * terms * nc)


def _visible(weight: NDArray[Any], wo: Array, wi: Array) -> NDArray[np.bool_]:
    """(V, L, T): entries with weight and both directions above the texel's horizon."""
    return ((np.asarray(weight) > 0) & (wo[:, None, :, 2] > 0)
            & (wi[None, :, :, 2] > 0))


def _texel_subset(counts: NDArray[np.int64], max_entries: int) -> NDArray[np.intp] | None:
    """Whole texels, seeded, whose entries stay within ``max_entries`` (None: all fit)."""
    if int(counts.sum()) <= max_entries:
        return None
    order = np.random.default_rng(0).permutation(counts.size)
    keep = order[np.cumsum(counts[order]) <= max_entries]
    return np.sort(keep if keep.size else order[:1])


def _texel_chunks(counts: NDArray[np.int64], max_entries: int) -> list[tuple[int, int]]:
    """Consecutive texel ranges of at most ``max_entries`` entries (a texel alone may
    exceed it)."""
    out, lo, acc = [], 0, 0
    for t, c in enumerate(counts.tolist()):
        if acc and acc + c > max_entries:
            out.append((lo, t))
            lo, acc = t, 0
        acc += c
    out.append((lo, counts.size))
    return out


def refit(terms: Terms, wo: NDArray[Any], wi: NDArray[Any], weight: NDArray[Any],
          knots: tuple[int, int, int] = DEFAULT_KNOTS, smoothness: float = 1e-1,
          ridge: float = 1e-3, sweeps: int = 4, flat_phi_d: float = 1e4,
          max_entries: int = MAX_REFIT_ENTRIES) -> DirectionalMaterial:
    """The angular refit of ``terms`` (module docstring): ``wo`` (V, T, 3), ``wi``
    (L, T, 3) local unit directions, ``weight`` (V, L, T) ≥ 0 (the training mask; entries
    with a direction below the texel's horizon count 0). ``sweeps`` block-coordinate
    passes (each ``f_k`` against the others' residual, then every texel's coefficients) of
    ``Σ w (cos θi Σ_k f_k S[t,k,:] − X̂)² + Σ_k λ_k (‖Δ² f_k‖² + flat_phi_d ‖∂_φd f_k‖²)``
    follow the start from ``B``. ``flat_phi_d`` (first differences along φd) keeps f_k flat
    in φd unless the data insist: a capture's few (view, light) pairs leave most φd cells
    empty (planar tiny capture: held-out SER 1.2 with it 0, 0.37 with 1e4).

    More than ``max_entries`` entries: the tables are fitted on a seeded subset of whole
    texels holding at most that many, then every other texel's coefficients are solved
    against them in texel chunks of at most that many (ridge towards the model's own
    ``C``), so memory stays bounded (:func:`refit_peak_bytes`)."""
    V, L, T, nc = terms.shape
    wo = np.asarray(wo, np.float64)
    wi = np.asarray(wi, np.float64)
    if wo.shape != (V, T, 3) or wi.shape != (L, T, 3):
        raise ValueError(f"wo must be ({V}, {T}, 3) and wi ({L}, {T}, 3), got {wo.shape}, "
                         f"{wi.shape}")
    weight = np.asarray(weight)
    vis = _visible(weight, wo, wi)
    counts = vis.sum(axis=(0, 1), dtype=np.int64)
    if not counts.any():
        raise ValueError("no entry to refit: every weight is 0")
    del vis
    axes = make_axes(list(knots), False)
    sub = _texel_subset(counts, max_entries)
    if sub is None:
        table, S = _refit_texels(axes, terms, wo, wi, weight, smoothness, ridge, sweeps,
                                 flat_phi_d)
    else:
        part = Terms(terms.B, terms.C[:, sub, :], (V, L, int(sub.size), nc))
        table, S_sub = _refit_texels(axes, part, wo[:, sub], wi[:, sub], weight[:, :, sub],
                                     smoothness, ridge, sweeps, flat_phi_d)
        S = terms.C.transpose(1, 0, 2).copy()  # (T, K, 3)
        for lo, hi in _texel_chunks(counts, max_entries):
            chunk = Terms(terms.B, terms.C[:, lo:hi, :], (V, L, hi - lo, nc))
            d = _Design(axes, chunk, wo[:, lo:hi], wi[:, lo:hi], weight[:, :, lo:hi])
            if d.n:
                S[lo:hi] = d.coefficients(table, S[lo:hi], ridge)
        S[sub] = S_sub
    sizes = tuple(ax.knots for ax in axes)
    return DirectionalMaterial(axes, table.reshape((table.shape[0], *sizes)), S,
                               {"smoothness": smoothness, "flat_phi_d": flat_phi_d,
                                "ridge": ridge, "sweeps": sweeps})


class _Design:
    """The entries of ``terms``' texels with weight: their trilinear design ``A`` (cos θi
    times the 8 knot weights), weights, texels, the model's values ``Xh`` and ``B`` rows."""

    def __init__(self, axes: tuple[Axis, ...], terms: Terms, wo: Array, wi: Array,
                 weight: NDArray[Any]) -> None:
        V, L, T, nc = terms.shape
        G = int(np.prod([ax.knots for ax in axes]))
        W = np.where(_visible(weight, wo, wi), np.asarray(weight, np.float64), 0.0)
        index = np.nonzero(W)
        v, li, t = index
        self.n, self.T, self.nc, self.G = len(v), T, nc, G
        idx, w8, cos_i = _entry_angles(axes, wo, wi, index)
        self.A = sp.csr_matrix(((w8 * cos_i[:, None]).ravel(),
                                (np.repeat(np.arange(self.n), 8), idx.ravel())),
                               shape=(self.n, G))
        self.wn = W[index]
        self.t = t
        self.Y = terms.B[v * L + li]  # (N, K)
        self.Xh = np.einsum("nk,knc->nc", self.Y, terms.C[:, t, :])  # the model's values

    def coefficients(self, table: Array, S: Array, ridge: float) -> Array:
        """Every texel's (K, 3) coefficients against ``table``, ridge towards ``S``."""
        K = table.shape[0]
        Dk = self.A @ table.T  # (N, K): cos θi f_k at each entry
        DtD = np.zeros((self.T, K, K))
        DtX = np.zeros((self.T, K, self.nc))
        wn, t = self.wn, self.t
        np.add.at(DtD, t, wn[:, None, None] * Dk[:, :, None] * Dk[:, None, :])
        np.add.at(DtX, t, wn[:, None, None] * Dk[:, :, None] * self.Xh[:, None, :])
        mu = ridge * np.trace(DtD, axis1=1, axis2=2) / K + 1e-12
        return np.asarray(np.linalg.solve(DtD + mu[:, None, None] * np.eye(K),
                                          DtX + mu[:, None, None] * S))


def _refit_texels(axes: tuple[Axis, ...], terms: Terms, wo: Array, wi: Array,
                  weight: NDArray[Any], smoothness: float, ridge: float, sweeps: int,
                  flat_phi_d: float) -> tuple[Array, Array]:
    """:func:`refit`'s alternation on all of ``terms``' texels: (tables (K, G), S (T, K, 3))."""
    from scipy.sparse.linalg import cg

    d = _Design(axes, terms, wo, wi, weight)
    A, wn, t, Y, Xh, G, K = d.A, d.wn, d.t, d.Y, d.Xh, d.G, terms.K
    D2 = differences(axes, 2)
    D1 = differences(axes, 1, (0.0, 0.0, 1.0))  # φd: flat unless the data say otherwise
    P = (D2.T @ D2 + flat_phi_d * (D1.T @ D1)).tocsr()
    eye = sp.identity(G, format="csr")

    def solve(r: Array, rhs: Array, x0: Array) -> Array:
        """argmin_f Σ r (A f − y)² + λ ‖Δ² f‖², given Aᵀ r y; λ relative to the data.
        Conjugate gradients (Jacobi-preconditioned, warm-started: a sweep moves f little)."""
        N_k = (A.T @ sp.diags(r) @ A).tocsr()
        scale = max(float(N_k.diagonal().sum()) / G, 1e-300)
        lhs = (N_k + smoothness * scale * P + 1e-10 * scale * eye).tocsr()
        diag = lhs.diagonal()
        pre = sp.diags(1.0 / np.where(diag > 0, diag, 1.0))
        x, _ = cg(lhs, rhs, x0=x0, rtol=1e-10, maxiter=4 * G, M=pre)
        return np.asarray(x)

    # start: each f_k fitted to B[:, k] (cos θi f_k ≈ B), weighted by the texel's use of k
    energy = np.einsum("ktc,ktc->kt", terms.C, terms.C)
    table = np.zeros((K, G))
    for k in range(K):
        r = wn * energy[k, t]
        table[k] = solve(r, A.T @ (r * Y[:, k]), table[k])
    S = terms.C.transpose(1, 0, 2).copy()  # (T, K, 3)
    S = d.coefficients(table, S, ridge)
    for _ in range(sweeps):
        Dk = A @ table.T
        Sn = S[t]  # (N, K, 3)
        resid = Xh - np.einsum("nk,nkc->nc", Dk, Sn)
        for k in range(K):
            own = Dk[:, k:k + 1] * Sn[:, k, :]
            target = resid + own  # what term k must explain
            e = np.einsum("nc,nc->n", Sn[:, k, :], Sn[:, k, :])
            r = wn * e
            num = np.einsum("nc,nc->n", Sn[:, k, :], target)
            table[k] = solve(r, A.T @ (wn * num), table[k])
            Dk[:, k] = A @ table[k]
            resid = target - Dk[:, k:k + 1] * Sn[:, k, :]
        S = d.coefficients(table, S, ridge)
    return table, S


def interpolate(model: Any, wo: NDArray[Any], wi: NDArray[Any], weight: NDArray[Any],
                max_terms: int = MAX_TERMS, knots: tuple[int, int, int] = DEFAULT_KNOTS,
                smoothness: float = 1e-1, ridge: float = 1e-3, sweeps: int = 4,
                flat_phi_d: float = 1e4) -> DirectionalMaterial:
    """A fitted dense model of ``X[view, light, texel, channel]`` as a material at any
    direction pair: :func:`model_terms`, :func:`compress`, :func:`refit`."""
    terms = model_terms(model)
    small, err = compress(terms, max_terms)
    out = refit(small, wo, wi, weight, knots, smoothness, ridge, sweeps, flat_phi_d)
    out.info.update(source_terms=terms.K, truncation_error=err)
    return out
