"""``SSF``: the scikit-learn style shell over :func:`fitting.ssf.als.fit_ssf`."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fitting.base import InvalidParams, NotFittedError, get_params, param_names
from fitting.samples import Samples
from fitting.ssf.als import (
    Callback,
    ChunkMapper,
    FitResult,
    checkpoint_arrays,
    fit_ssf,
    sequential_map,
    state_from_arrays,
)
from fitting.ssf.angles import PARAMETERISATIONS, Axis, make_axes
from fitting.ssf.kernels import (
    DEFAULT_BLOCK,
    DEFAULT_RIDGE,
    Execution,
    SSFState,
    execution,
    predict_values,
)
from fitting.ssf.schema import COEFFICIENTS, COEFFICIENTS_V1, coefficient_name, coefficients

R = TypeVar("R")
FORMAT = "matacq.ssf"
#: 2: the coefficients component by component (``coefficients/<c>``, fitting/ssf/schema.py);
#: 1: texel-major ``coefficients`` (T, C, 3), still read.
FORMAT_VERSION = 2


def _components(arrays: dict[str, Any]) -> int:
    """C of arrays whose metadata does not say it (a hand-built dict): from the layout."""
    if COEFFICIENTS_V1 in arrays:
        return int(np.shape(arrays[COEFFICIENTS_V1])[1])
    return sum(1 for k in arrays if k.startswith(COEFFICIENTS))


def split_samples(samples: Samples, chunk_size: int) -> list[Samples]:
    """Contiguous chunks of about ``chunk_size``; cut at texel boundaries when sorted."""
    n = len(samples)
    if n <= chunk_size:
        return [samples]
    texel = samples.texel
    cuts = np.arange(chunk_size, n, chunk_size)
    if bool(np.all(texel[1:] >= texel[:-1])):
        cuts = np.unique(np.searchsorted(texel, texel[cuts], side="left"))
        cuts = cuts[cuts > 0]
    edges = np.concatenate(([0], cuts, [n]))
    return [samples.take(slice(int(a), int(b))) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _is_int(v: Any) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _directions(w: ArrayLike) -> NDArray[np.floating]:
    """(N, 3) directions, keeping float32 input as float32 (as the fit computes angles)."""
    arr = np.asarray(w)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    return arr.reshape(-1, 3)


class SSF:
    """Sum of separable functions fitted to irregular samples (ALGORITHMS.md §2).

    Parameters
    ----------
    components : separation rank C.
    knots : knots per axis, one int for all or a tuple ``(θh, θd, φd[, φh])``;
        None gives (24, 12, 12[, 24]).
    anisotropic : add φh (D = 4).
    lambda_angular : relative weight of the squared second differences.
    lambda_spatial : relative weight of the non-local spatial term (0: off).
    landmarks : Nyström landmark texels of the appearance affinity.
    max_iter, tol : ALS sweeps and relative data-loss change that stops them.
    seed : picks the landmarks (the only random choice).
    ridge : per-texel Tikhonov weight on the coefficients, relative to trace(H_t)/C.
    chunk_size : samples per chunk when ``fit`` gets one ``Samples``.
    block_size : samples per vectorised block inside a chunk (memory bound).
    """

    def __init__(
        self,
        components: int = 4,
        knots: int | tuple[int, ...] | None = None,
        anisotropic: bool = False,
        lambda_angular: float = 1e-3,
        lambda_spatial: float = 0.0,
        landmarks: int = 64,
        max_iter: int = 30,
        tol: float = 1e-4,
        seed: int = 0,
        ridge: float = DEFAULT_RIDGE,
        chunk_size: int = 1 << 20,
        block_size: int = DEFAULT_BLOCK,
    ) -> None:
        self.components = components
        self.knots = knots
        self.anisotropic = anisotropic
        self.lambda_angular = lambda_angular
        self.lambda_spatial = lambda_spatial
        self.landmarks = landmarks
        self.max_iter = max_iter
        self.tol = tol
        self.seed = seed
        self.ridge = ridge
        self.chunk_size = chunk_size
        self.block_size = block_size

    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters as JSON-able values (a job's parameter record)."""
        out = get_params(self)
        if isinstance(out["knots"], tuple | list):
            out["knots"] = [int(k) for k in out["knots"]]
        return out

    def set_params(self, **params: Any) -> SSF:
        names = param_names(type(self))
        for name, value in params.items():
            if name not in names:
                raise ValueError(f"unknown parameter {name!r}")
            setattr(self, name, value)
        return self

    def check_params(self) -> None:
        """Raise :class:`~fitting.base.InvalidParams` for values no fit can use."""
        for name, least in (("components", 1), ("landmarks", 1), ("max_iter", 0),
                            ("chunk_size", 1), ("block_size", 1)):
            value = getattr(self, name)
            if not _is_int(value) or value < least:
                raise InvalidParams(f"{name} must be an integer >= {least}, got {value!r}", name)
        for name in ("lambda_angular", "lambda_spatial", "tol", "ridge"):
            value = getattr(self, name)
            if not _is_real(value) or not value >= 0:
                raise InvalidParams(f"{name} must be a number >= 0, got {value!r}", name)
        try:
            self._axes()
        except (TypeError, ValueError) as exc:
            raise InvalidParams(f"knots: {exc}", "knots") from None

    def _axes(self) -> tuple[Axis, ...]:
        knots = tuple(self.knots) if isinstance(self.knots, list) else self.knots
        return make_axes(knots, self.anisotropic)

    def fit(
        self,
        samples: Samples | Sequence[Any],
        n_texels: int | None = None,
        callback: Callback | None = None,
        *,
        map_chunks: ChunkMapper | None = None,
        warm_start: dict[str, NDArray[Any]] | None = None,
        eval_set: Samples | None = None,
        backend: str | None = None,
        threads: int | None = None,
    ) -> SSF:
        """Fit to one ``Samples`` or to a sequence of chunks (see the package docstring).

        ``callback(iteration, info)`` runs after every sweep; ``info`` has
        ``loss``, ``ser``, ``rms``, ``delta``, ``seconds``, ``converged`` (and
        ``eval_ser``/``eval_rms`` with ``eval_set``) and ``checkpoint``, a
        zero-argument function returning the resumable state as arrays, and
        ``snapshot``, one returning this sweep's material as :meth:`to_arrays` does
        (so a caller can keep the best sweep); return True to stop. ``warm_start``
        takes such a checkpoint and continues it.
        ``backend`` and ``threads`` choose how the sample passes run (None: the process
        default, see :func:`fitting.ssf.kernels.execution`); every chunk function carries
        them, so they hold on whichever worker ``map_chunks`` runs it.
        """
        self.check_params()
        if isinstance(samples, Samples):
            chunks: Sequence[Any] = split_samples(samples, int(self.chunk_size))
        else:
            chunks = list(samples)
        run = Execution(backend, threads)
        mapper = sequential_map if map_chunks is None else map_chunks

        def mapped(fn: Callable[[Samples], R], handles: Sequence[Any], /) -> list[R]:
            return mapper(partial(run, fn), handles)

        relay = None if callback is None else partial(self._relay, callback)
        with execution(backend, threads):
            result = self._fit_chunks(chunks, n_texels, relay, mapped, warm_start, eval_set)
        self._set_result(result)
        return self

    def _relay(self, callback: Callback, iteration: int, info: dict[str, Any]) -> bool | None:
        """``callback`` with this sweep's ``snapshot`` added to ``info``."""
        checkpoint = info.get("checkpoint")
        if checkpoint is not None:
            info["snapshot"] = partial(self._snapshot, checkpoint, iteration)
        return callback(iteration, info)

    def _snapshot(self, checkpoint: Callable[[], dict[str, NDArray[Any]]],
                  iteration: int) -> dict[str, Any]:
        """The material of a sweep (its ``checkpoint``) as :meth:`to_arrays` gives it."""
        arrays = checkpoint()
        model = type(self)(**self.get_params())
        state = state_from_arrays(self._axes(), arrays)
        model._set_result(FitResult(state, [], bool(arrays["converged"])))
        model.n_iter_ = iteration
        return model.to_arrays()

    def _fit_chunks(self, chunks: Sequence[Any], n_texels: int | None,
                    callback: Callback | None, map_chunks: ChunkMapper,
                    warm_start: dict[str, NDArray[Any]] | None,
                    eval_set: Samples | None) -> FitResult:
        return fit_ssf(
            chunks,
            axes=self._axes(),
            components=int(self.components),
            lambda_angular=float(self.lambda_angular),
            lambda_spatial=float(self.lambda_spatial),
            landmarks=int(self.landmarks),
            max_iter=int(self.max_iter),
            tol=float(self.tol),
            seed=int(self.seed),
            n_texels=n_texels,
            map_chunks=map_chunks,
            callback=callback,
            warm_start=warm_start,
            eval_set=eval_set,
            ridge=float(self.ridge),
            block_size=int(self.block_size),
        )

    def _set_result(self, result: FitResult) -> None:
        self.result_ = result
        self.state_ = result.state
        self.axes_ = result.state.axes
        self.coefficients_ = result.state.coefficients
        self.factors_ = result.state.factors
        self.knots_ = tuple(ax.positions() for ax in result.state.axes)
        self.history_ = result.history
        self.n_iter_ = result.n_iter
        self.converged_ = result.converged
        self.stopped_ = result.stopped
        self.landmarks_ = result.landmarks

    def _check_fitted(self) -> SSFState:
        if not hasattr(self, "state_"):
            raise NotFittedError("SSF is not fitted; call fit() or from_arrays() first")
        state: SSFState = self.state_
        return state

    def _predict(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike, brdf: bool) -> NDArray[np.float64]:
        state = self._check_fitted()
        t = np.asarray(texel, dtype=np.int64).reshape(-1)
        i = _directions(wi)
        o = _directions(wo)
        if not (t.shape[0] == i.shape[0] == o.shape[0]):
            raise ValueError(f"texel, wi, wo lengths differ: {t.shape[0]}, {i.shape[0]}, {o.shape[0]}")
        if t.size and (t.min() < 0 or t.max() >= state.n_texels):
            raise ValueError(f"texel index out of range [0, {state.n_texels})")
        return predict_values(state, t, i, o, brdf=brdf, block_size=int(self.block_size))

    def predict(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike) -> NDArray[np.float64]:
        """Model value ``cos θi · ρ̃`` (N, 3): the same quantity as ``Samples.value``."""
        return self._predict(texel, wi, wo, brdf=False)

    def predict_brdf(self, texel: ArrayLike, wi: ArrayLike, wo: ArrayLike) -> NDArray[np.float64]:
        """Model BRDF ``ρ̃`` (N, 3)."""
        return self._predict(texel, wi, wo, brdf=True)

    @property
    def nbytes(self) -> int:
        """Bytes of the material arrays (coefficients, knot values, knot positions)."""
        state = self._check_fitted()
        return int(
            state.coefficients.nbytes
            + sum(f.nbytes for f in state.factors)
            + sum(ax.positions().nbytes for ax in state.axes)
        )

    def checkpoint(self) -> dict[str, NDArray[Any]]:
        """Resumable state (plain arrays) for ``fit(..., warm_start=...)``."""
        self._check_fitted()
        return checkpoint_arrays(self.result_)

    def to_arrays(self) -> dict[str, Any]:
        """The material: arrays plus a JSON-able ``meta`` entry.

        ``coefficients/<c>`` (T, 3) per component ``c`` (in component order, so a
        prefix of a package holds the first components whole); per axis ``factor_<name>`` (C, K) knot
        values and ``knots_<name>`` (K,) knot positions in radians. ``meta``
        has the parameterisation, the axes (name, warp, range, knots) and the
        hyper-parameters. Value = ``cos θi · Σ_c S[t,c,:] Π_d f_{c,d}(a_d)``
        with each factor linear in its warped coordinate (see ``angles``).
        """
        state = self._check_fitted()
        out: dict[str, Any] = {
            "meta": {
                "format": FORMAT,
                "version": FORMAT_VERSION,
                "model": "ssf",
                "parameterisation": PARAMETERISATIONS[int(state.anisotropic)],
                "axes": [
                    {"name": ax.name, "warp": ax.warp, "range": [0.0, ax.hi], "knots": ax.knots}
                    for ax in state.axes
                ],
                "n_texels": state.n_texels,
                "components": state.components,
                "value": "cos(theta_i) * brdf",
                "params": self.get_params(),
                "n_iter": self.n_iter_,
                "converged": self.converged_,
            },
        }
        for c in range(state.components):
            out[coefficient_name(c)] = np.ascontiguousarray(state.coefficients[:, c, :])
        for ax, f in zip(state.axes, state.factors, strict=True):
            out[f"factor_{ax.name}"] = f.copy()
            out[f"knots_{ax.name}"] = ax.positions()
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, Any], params: dict[str, Any] | None = None) -> SSF:
        """Rebuild from :meth:`to_arrays` (or an ssf array version 1's, texel-major
        ``coefficients``: :func:`fitting.ssf.schema.coefficients`); ``params``
        (hyper-parameters) override the stored ones."""
        meta = arrays["meta"]
        if meta.get("format") != FORMAT or int(meta.get("version", -1)) > FORMAT_VERSION:
            raise ValueError(f"not a {FORMAT} v{FORMAT_VERSION} material: {meta.get('format')!r}")
        params = {**meta["params"], **(params or {})}
        if isinstance(params.get("knots"), list):
            params["knots"] = tuple(params["knots"])
        model = cls(**params)
        axes = tuple(
            Axis(a["name"], float(a["range"][1]), a["warp"], int(a["knots"])) for a in meta["axes"]
        )
        state = SSFState(
            axes,
            tuple(np.array(arrays[f"factor_{ax.name}"], dtype=np.float64) for ax in axes),
            coefficients(arrays, int(meta.get("components") or _components(arrays))),
        )
        result = FitResult(state, [], bool(meta.get("converged", False)))
        model._set_result(result)
        model.n_iter_ = int(meta.get("n_iter", 0))
        return model
