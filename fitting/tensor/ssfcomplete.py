"""Completion of (view, light, texel, RGB) tensors by an SSF in each texel's local frame.

Low rank alone cannot extrapolate in angle (with every grazing (view, light)
pair missing, whole rows of the view and light factors are unknown), and a
half/difference model in one global frame (``halfdiff``) cannot represent a
surface whose per-texel normals differ. This model uses the per-entry *local*
directions instead — what a capture's dense tensor provides
(``DenseTensor.directions()`` → ``wo[view, texel, 3]``, ``wi[light, texel, 3]``)
— and fits the SSF of ALGORITHMS.md §2 (:class:`fitting.ssf.SSF`) to the
observed entries as irregular samples:

    X[v, l, t, :] ≈ cos θi · Σ_c S[t, c, :] Π_d f_{c,d}(a_d(wi[l, t], wo[v, t]))

with ``a = (θh, θd, φd[, φh])`` of the local directions. Every entry, observed
or not, is then predicted by ``SSF.predict``: a missing grazing configuration of
one texel lies, in (θh, θd, φd), inside the domain that other configurations
(of that texel, and through the shared factors, of every texel) cover.

- The tensor must be 4-D ``(V, L, T, 3)`` in that mode order (channel = RGB).
- ``wo`` is ``(V, T, 3)`` or ``(V, 3)`` (one frame for all texels), ``wi``
  ``(L, T, 3)`` or ``(L, 3)``; lists or arrays, unit vectors in the local frame
  (normal +z). They are kept as float32 arrays and written by ``to_arrays``
  (``wo``, ``wi``), so a loaded model needs no directions in its parameters.
- Masks: an entry ``(v, l, t)`` is one sample when all its channels are
  observed (the SSF weights whole RGB samples); partially observed triples are
  left out.
- ``nbytes`` counts the material only (coefficients ``T × C × 3`` and the
  angular factors, in ``dtype``), not the directions, which are the capture's
  geometry.
- Budget: the material holds ``T · C · 3`` coefficients and ``C · Σ knots`` factor
  values, so where ``components`` is None ``C = ⌊(ratio · V·L·T·3) / (3T + Σ knots)⌋``,
  clipped to [1, 8] (the SSF's cost grows with C²).
- Random access costs one SSF evaluation per entry (D two-tap lookups and a
  C-term sum).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from fitting.samples import Samples
from fitting.ssf import SSF, SSFState, make_axes, predict_values

from .base import Callback, TensorModel, notify
from .budget import DEFAULT_RATIO, Estimate, budget_floats, clip, entries, gib

Array = NDArray[np.float64]
F32 = NDArray[np.float32]

_DIRS = ("wo", "wi")


def _ssf_state(sweep: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """The learnt attributes of an :class:`SSFCompletion` whose SSF is ``sweep()``."""
    ssf = SSF.from_arrays(sweep())
    return {"coefficients": np.asarray(ssf.coefficients_, dtype=np.float64),
            "factors": [np.asarray(f, dtype=np.float64) for f in ssf.factors_]}


def _per_texel(w: Any, n: int, T: int, name: str) -> F32:
    """Directions as a float32 ``(n, T, 3)`` array (``(n, 3)`` is broadcast over texels)."""
    a = np.asarray(w, dtype=np.float32)
    if a.shape == (n, 3):
        a = np.broadcast_to(a[:, None, :], (n, T, 3))
    if a.shape != (n, T, 3):
        raise ValueError(f"{name} must be ({n}, {T}, 3) or ({n}, 3), got {a.shape}")
    return np.ascontiguousarray(a)


class SSFCompletion(TensorModel):
    """SSF completion of ``(V, L, T, 3)`` tensors from per-texel local directions.

    Parameters: ``wo`` (V × T × 3 or V × 3), ``wi`` (L × T × 3 or L × 3), and
    the SSF's ``components``, ``knots``, ``anisotropic``, ``lambda_angular``,
    ``lambda_spatial``, ``landmarks``, ``max_iter``, ``tol``, ``seed``,
    ``ridge`` (None: the SSF default); ``dtype`` of the stored material; ``ratio``
    (package size ÷ the tensor's) sets ``components`` where that is None.
    """

    name = "ssf-complete"
    _state = ("coefficients", "factors")
    handles_missing = True
    #: parameters kept among the arrays (``to_arrays``), not in a material's metadata
    array_params = _DIRS

    def __init__(
        self, wo: Any = None, wi: Any = None, components: int | None = None,
        ratio: float | None = DEFAULT_RATIO, knots: int | list[int] | None = None,
        anisotropic: bool = False, lambda_angular: float = 1e-3, lambda_spatial: float = 0.0,
        landmarks: int = 64, max_iter: int = 30, tol: float = 1e-4, seed: int = 0,
        ridge: float | None = None, dtype: str = "float32",
    ) -> None:
        self.wo = wo
        self.wi = wi
        self.components = components
        self.ratio = ratio
        self.knots = knots
        self.anisotropic = anisotropic
        self.lambda_angular = lambda_angular
        self.lambda_spatial = lambda_spatial
        self.landmarks = landmarks
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.ridge = ridge
        self.dtype = dtype

    coefficients_: NDArray[Any]
    factors_: list[NDArray[Any]]
    wo_: F32
    wi_: F32

    @classmethod
    def directions_params(cls, wo: Any, wi: Any) -> dict[str, Any]:
        """``wo``/``wi`` from a capture's per-texel local directions: each texel's own."""
        return {"wo": wo, "wi": wi}

    # --------------------------------------------------------------- helpers
    def _knots(self) -> int | tuple[int, ...] | None:
        return tuple(self.knots) if isinstance(self.knots, list | tuple) else self.knots

    def _knot_sum(self) -> int:
        return sum(a.knots for a in make_axes(self._knots(), bool(self.anisotropic)))

    def resolved_components(self, shape: tuple[int, ...]) -> int:
        """The SSF components ``fit`` uses on ``shape``: ``components``, else the budget's."""
        if self.components is not None:
            return int(self.components)
        if self.ratio is None:
            raise ValueError("ssf-complete needs components or a ratio")
        T = shape[2] if len(shape) == 4 else 1
        return clip(budget_floats(shape, self.ratio) / (3 * T + self._knot_sum()), 1, 8)

    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        if len(shape) != 4:
            raise ValueError(f"ssf-complete needs a (views, lights, texels, 3) tensor, got {shape}")
        V, L, T, _ = shape
        C = self.resolved_components(shape)
        E, n = entries(shape), V * L * T
        dirs = 4 * 3 * (V + L) * T  # wo, wi (float32) travel with the package
        package = self._package(T * C * 3 + C * self._knot_sum(), shape, dirs)
        # the directions as float32 (V+L)·T·3, the samples (index arrays, gathered
        # directions and values, 3 × 8 + 48 B each) and the SSF's own per-sample and
        # per-texel work (≈ 4 copies of the samples, normal equations of C² + 3C float64)
        work = dirs + 8 * 3 * n + 4 * 48 * n + T * (32 * (C * C + 3 * C) + 64)
        peak = self._input_bytes(shape) + work
        return Estimate(peak, package,
                        f"{C} components, {T} texels (with the {gib(dirs)} of directions); "
                        f"peak {gib(peak)}: the {E}-entry tensor, {n} samples × 48 B × 5")

    def _ssf(self, shape: tuple[int, ...]) -> SSF:
        extra: dict[str, Any] = {} if self.ridge is None else {"ridge": float(self.ridge)}
        return SSF(
            components=self.resolved_components(shape), knots=self._knots(), anisotropic=bool(self.anisotropic),
            lambda_angular=float(self.lambda_angular), lambda_spatial=float(self.lambda_spatial),
            landmarks=int(self.landmarks), max_iter=int(self.max_iter), tol=float(self.tol),
            seed=int(self.seed), **extra,
        )

    def _directions(self, shape: tuple[int, ...]) -> tuple[F32, F32]:
        if len(shape) != 4 or shape[3] != 3:
            raise ValueError(f"ssf-complete needs a (views, lights, texels, 3) tensor, got shape {shape}")
        if self.wo is None or self.wi is None:
            raise ValueError("ssf-complete needs the local view (wo) and light (wi) directions")
        V, L, T, _ = shape
        return _per_texel(self.wo, V, T, "wo"), _per_texel(self.wi, L, T, "wi")

    # ------------------------------------------------------------------- fit
    def _fit(self, X: Array, mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        self.wo_, self.wi_ = self._directions(X.shape)
        V, L, T, _ = X.shape
        obs: NDArray[np.bool_] = np.ones((V, L, T), bool) if mask is None else np.all(mask, axis=3)
        # samples sorted by texel (the SSF chunks then cut at texel boundaries)
        t, v, li = np.nonzero(np.transpose(obs, (2, 0, 1)))
        if t.size == 0:
            raise ValueError("ssf-complete needs at least one fully observed (view, light, texel) entry")
        samples = Samples.from_arrays(
            t, self.wi_[li, t], self.wo_[v, t], X[v, li, t, :], None
        )

        def cb(it: int, info: dict[str, Any]) -> bool:
            # SSF's ser is mean squared error / mean power on the samples: error = sqrt
            sweep = info.get("snapshot")  # the SSF of this sweep, as SSF.to_arrays gives it
            state = None if sweep is None else partial(_ssf_state, sweep)
            return notify(callback, it, error=float(np.sqrt(max(float(info["ser"]), 0.0))), loss=info["loss"],
                          state=state)

        ssf = self._ssf(X.shape).fit(samples, n_texels=T, callback=cb)
        self.coefficients_ = np.asarray(ssf.coefficients_, dtype=np.float64)
        self.factors_ = [np.asarray(f, dtype=np.float64) for f in ssf.factors_]
        self.history_ = ssf.history_
        self.n_iter_ = ssf.n_iter_

    def _loaded(self) -> None:
        axes = make_axes(self._knots(), bool(self.anisotropic))
        self._ssf_state = SSFState(
            axes,
            tuple(np.asarray(f, dtype=np.float64) for f in self.factors_),
            np.asarray(self.coefficients_, dtype=np.float64),
        )

    # ------------------------------------------------------------ decompress
    def _predict(self, v: NDArray[np.intp], li: NDArray[np.intp], t: NDArray[np.intp]) -> Array:
        return predict_values(self._ssf_state, t, self.wi_[li, t], self.wo_[v, t])

    def _decompress(self) -> NDArray[Any]:
        V, L, T, C = self.shape_
        v, li, t = (a.ravel() for a in np.meshgrid(np.arange(V), np.arange(L), np.arange(T), indexing="ij"))
        Y = self._predict(v, li, t).reshape(V, L, T, C)
        return Y.astype(self.compute_dtype)

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[Any]:
        v, li, t, c = idx
        vals = self._predict(v, li, t)
        return vals[np.arange(vals.shape[0]), c].astype(self.compute_dtype)

    # --------------------------------------------------------------- storage
    @property
    def nbytes(self) -> int:
        """Bytes of the material (coefficients and factors), not of the directions."""
        self._check_fitted()
        return int(self.coefficients_.nbytes + sum(f.nbytes for f in self.factors_))

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        out = super().to_arrays()
        out["wo"] = self.wo_
        out["wi"] = self.wi_
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]], params: dict[str, Any]) -> Self:
        model = super().from_arrays({k: v for k, v in arrays.items() if k not in _DIRS}, params)
        model.wo_, model.wi_ = (np.ascontiguousarray(arrays[k], dtype=np.float32) for k in _DIRS)
        return model
