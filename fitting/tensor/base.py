"""The one estimator interface shared by every tensor model.

A model is built from plain-data hyper-parameters (``__init__`` stores them and
does nothing else), learns state named with a trailing underscore in ``fit``,
and afterwards offers:

- ``decompress()`` — the whole approximated tensor (float32, or float64 where
  the stored dtype is float64);
- ``decompress_at(indices)`` — values at given entries without forming the
  tensor (``indices``: a tuple of integer arrays, one per mode and broadcast
  together, or an ``(n, ndim)`` integer array); equals ``decompress()[indices]``
  (for the array form: ``decompress()[tuple(indices.T)]``);
- ``nbytes`` — the bytes of the stored state in its stated ``dtype`` (float32
  by default, ``"float16"`` on request; index arrays use the smallest unsigned
  integer type that holds them, so sparse codes count as value + index);
- ``to_arrays()`` / ``from_arrays(arrays, params)`` — a flat ``dict[str, ndarray]``
  plus the JSON-able ``get_params()``;
- ``fit(X, mask=None, callback=None)`` where ``callback(iteration, info)`` may
  return True to stop (a cancelled job); ``info`` holds at least ``"error"``,
  the relative residual ``‖M⊙(X − X̃)‖ / ‖M⊙X‖`` the model tracks, and, where the
  iteration's state is a model worth keeping, ``"snapshot"``: a zero-argument
  function returning that state as ``to_arrays()`` will (so a caller can evaluate
  held-out entries, stop early and keep the best iterate; :mod:`fitting.base`).
  An algorithm reports its state as ``state=`` (a dict of the learnt attributes
  without their underscore, or a function returning one); :meth:`TensorModel.fit`
  turns it into the snapshot.

Fitting computes in float64; the learnt arrays are cast to ``dtype`` once at the
end, so the reported size and the decompressed values agree.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any, ClassVar, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fitting.base import Callback, InvalidParams, NotFittedError, get_params

from .budget import RATIO_BOUNDS, Estimate, check_ratio, entries, itemsize
from .ops import as_mask, as_tensor, index_shape, normalize_indices

__all__ = ["Callback", "InvalidParams", "NotFittedError", "TensorModel"]

STORAGE_DTYPES: dict[str, type[np.floating[Any]]] = {
    "float16": np.float16,
    "float32": np.float32,
    "float64": np.float64,
}


def index_dtype(n: int) -> type[np.unsignedinteger[Any]]:
    """Smallest unsigned integer type that can index ``n`` items."""
    if n <= 1 << 8:
        return np.uint8
    if n <= 1 << 16:
        return np.uint16
    return np.uint32


def notify(callback: Callback | None, iteration: int, **info: Any) -> bool:
    """Call the progress callback; True means the caller must stop."""
    return bool(callback(iteration, info)) if callback is not None else False


class TensorModel:
    """Base class: parameter handling, storage dtype, serialisation, index checks."""

    name: ClassVar[str] = ""
    #: names of learnt attributes (without the trailing underscore); each is an
    #: array or a list of arrays
    _state: ClassVar[tuple[str, ...]] = ()
    #: True for models that accept a mask with missing entries
    handles_missing: ClassVar[bool] = False
    #: True for models that read a float32 (or float64) tensor and a boolean mask as they
    #: are given (broadcast views included) instead of the float64 and mask copies ``fit``
    #: makes for the others (:meth:`_input_bytes`)
    lean_input: bool = False

    dtype: str

    #: :class:`~fitting.tensor.completion.EM`'s parameters where a fit job wraps this
    #: model in EM for a tensor with gaps (:func:`fitting.registry.make_dense`); empty: EM's
    #: own defaults
    em_defaults: ClassVar[dict[str, Any]] = {}

    #: Entries of a :meth:`decompress_slab` worth computing at once, for a caller that
    #: needs most of a slab's entries (the fit job's training errors); 0: this model's slab
    #: is no cheaper than ``decompress_at`` on its grid (index arrays and gathered factor
    #: rows), so such a caller gathers the entries it needs instead. PCA: one matrix
    #: product, 4 B an entry
    slab_entries: ClassVar[int] = 0

    #: JSON Schema bounds of numeric parameters (``GET /v1/models`` merges them in)
    param_bounds: ClassVar[dict[str, dict[str, float]]] = {"ratio": RATIO_BOUNDS}

    #: every subclass with a name, by name (how EM finds its inner model)
    _by_name: ClassVar[dict[str, type[TensorModel]]] = {}

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.name:
            TensorModel._by_name[cls.name] = cls

    @classmethod
    def model_class(cls, name: str) -> type[TensorModel]:
        """The tensor model class called ``name``; ValueError when there is none."""
        if name not in TensorModel._by_name:
            raise InvalidParams(f"inner: unknown tensor model {name!r}; known: "
                                f"{sorted(TensorModel._by_name)}", "inner")
        return TensorModel._by_name[name]

    # ---------------------------------------------------------------- params
    def get_params(self) -> dict[str, Any]:
        """The constructor arguments as plain data (a job's parameter record)."""
        return get_params(self)

    def check_params(self) -> None:
        """Raise :class:`InvalidParams` for values ``fit`` would refuse whatever the data."""
        if self.dtype not in STORAGE_DTYPES:
            raise InvalidParams(
                f"dtype must be one of {sorted(STORAGE_DTYPES)}, got {self.dtype!r}", "dtype")
        try:
            check_ratio(getattr(self, "ratio", None))
        except ValueError as exc:
            raise InvalidParams(str(exc), "ratio") from None

    # -------------------------------------------------------------- estimate
    def estimate(self, shape: tuple[int, ...]) -> Estimate:
        """Peak memory and package size of fitting this model to a tensor of ``shape``
        (:mod:`fitting.tensor.budget`); from the shape and the params only."""
        raise NotImplementedError(f"{type(self).__name__} has no estimate")

    def _input_bytes(self, shape: tuple[int, ...]) -> int:
        """What ``fit`` itself copies: the float64 tensor and the boolean mask."""
        return 9 * entries(shape)

    def _package(self, floats: float, shape: tuple[int, ...], extra: int = 0) -> int:
        """Package bytes: ``floats`` in the storage dtype, ``extra`` bytes, and the shape."""
        lists = sum(1 for k in self._state if k == "factors")  # a list: its count, int64
        return int(math.ceil(floats)) * itemsize(self.dtype) + extra + 8 * (len(shape) + lists)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    # ------------------------------------------------------------------- fit
    def fit(
        self, X: ArrayLike, mask: ArrayLike | None = None, callback: Callback | None = None
    ) -> Self:
        """Fit the model to ``X`` (entries where ``mask`` is 0 are unknown)."""
        T = as_tensor(X, lean=self.lean_input)
        M = as_mask(mask, T.shape, lean=self.lean_input)
        if M is not None and not self.handles_missing:
            raise ValueError(
                f"model {self.name!r} fits complete tensors; use a completion model "
                "(wcp, wtucker, halrtc, em-tucker, em-cp, halfdiff, ssf-complete) for missing entries"
            )
        self.check_params()
        self.__dict__.pop("n_iter_", None)
        self.shape_ = T.shape
        self._fit(T, M, self.relay(callback, T.shape))
        self._cast()
        self._loaded()
        if not hasattr(self, "n_iter_"):  # models that track their error per iteration
            self.n_iter_ = len(getattr(self, "errors_", ()))
        return self

    def _fit(self, X: NDArray[np.float64], mask: NDArray[np.bool_] | None, callback: Callback | None) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------ snapshots
    def relay(self, callback: Callback | None, shape: tuple[int, ...]) -> Callback | None:
        """``callback`` with an iteration's ``state`` (see the module docstring) replaced
        by its ``snapshot``: the state as this model's :meth:`to_arrays` will store it."""
        if callback is None:
            return None
        outer = callback

        def relayed(iteration: int, info: dict[str, Any]) -> bool | None:
            state = info.pop("state", None)
            if state is not None and "snapshot" not in info:
                info["snapshot"] = lambda: self.snapshot(shape, state() if callable(state) else state)
            return outer(iteration, info)

        return relayed

    def snapshot(self, shape: tuple[int, ...], state: Mapping[str, Any]) -> dict[str, NDArray[Any]]:
        """:meth:`to_arrays` of a model in this one's place whose learnt attributes are
        ``state`` (mid-fit iterates, named without the trailing underscore): cast to the
        storage dtype as ``fit`` casts them at its end, and copied (the fit goes on
        updating its arrays)."""
        clone = copy.copy(self)
        clone.shape_ = tuple(shape)
        for key, value in state.items():
            setattr(clone, key + "_", list(value) if isinstance(value, list) else value)
        clone._cast()
        clone._loaded()
        return {k: np.array(v, copy=True) for k, v in clone.to_arrays().items()}

    def _cast(self) -> None:
        """Cast the learnt float arrays to the storage dtype."""
        dt = STORAGE_DTYPES[self.dtype]
        for key in self._state:
            v = getattr(self, key + "_")
            if isinstance(v, list):
                setattr(self, key + "_", [_cast(a, dt) for a in v])
            else:
                setattr(self, key + "_", _cast(v, dt))

    # ------------------------------------------------------------ decompress
    @property
    def compute_dtype(self) -> type[np.floating[Any]]:
        return np.float64 if self.dtype == "float64" else np.float32

    def decompress(self) -> NDArray[np.floating[Any]]:
        """The whole approximated tensor."""
        self._check_fitted()
        return self._decompress()

    def _decompress(self) -> NDArray[np.floating[Any]]:
        raise NotImplementedError

    def decompress_at(self, indices: ArrayLike | tuple[ArrayLike, ...]) -> NDArray[np.floating[Any]]:
        """Values at the given entries, without forming the whole tensor."""
        self._check_fitted()
        idx = normalize_indices(indices, self.shape_)
        vals = self._gather(idx)
        return vals.reshape(index_shape(indices))

    def _gather(self, idx: tuple[NDArray[np.intp], ...]) -> NDArray[np.floating[Any]]:
        raise NotImplementedError

    def decompress_slab(self, mode: int, lo: int, hi: int) -> NDArray[np.floating[Any]]:
        """The sub-tensor whose index along ``mode`` is in ``lo:hi`` (every other index
        whole), without forming the rest: ``decompress()[..., lo:hi, ...]``. A model with a
        cheaper form than :meth:`decompress_at` on that grid overrides
        :meth:`_decompress_slab` (PCA: rows of its unfolding, one matrix product)."""
        self._check_fitted()
        n = len(self.shape_)
        if not 0 <= mode < n or not 0 <= lo <= hi <= self.shape_[mode]:
            raise IndexError(f"slab {lo}:{hi} of mode {mode} is outside {self.shape_}")
        return self._decompress_slab(mode, lo, hi)

    def _decompress_slab(self, mode: int, lo: int, hi: int) -> NDArray[np.floating[Any]]:
        n = len(self.shape_)
        grid = tuple(
            (np.arange(lo, hi) if m == mode else np.arange(s)).reshape(
                [-1 if k == m else 1 for k in range(n)])
            for m, s in enumerate(self.shape_))
        return self.decompress_at(grid)

    # --------------------------------------------------------------- storage
    @property
    def nbytes(self) -> int:
        """Bytes of the stored state (floats in ``dtype``; indices as small unsigned ints)."""
        return int(sum(a.nbytes for k, a in self.to_arrays().items() if k != "shape"))

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """The learnt state as a flat dict of arrays (lists become ``name.0``, ``name.1``…)."""
        self._check_fitted()
        out: dict[str, NDArray[Any]] = {"shape": np.asarray(self.shape_, dtype=np.int64)}
        for key in self._state:
            v = getattr(self, key + "_")
            if isinstance(v, list):
                out[f"{key}.n"] = np.asarray(len(v), dtype=np.int64)
                for i, a in enumerate(v):
                    out[f"{key}.{i}"] = a
            else:
                out[key] = v
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, NDArray[Any]], params: dict[str, Any]) -> Self:
        """Rebuild a fitted model from :meth:`to_arrays` and :meth:`get_params`."""
        params = {_RENAMED.get(k, k): v for k, v in params.items() if k != "model"}
        obj = cls(**params)
        obj.shape_ = tuple(int(s) for s in np.asarray(arrays["shape"]))
        for key in cls._state:
            if f"{key}.n" in arrays:
                n = int(arrays[f"{key}.n"])
                setattr(obj, key + "_", [np.asarray(arrays[f"{key}.{i}"]) for i in range(n)])
            else:
                setattr(obj, key + "_", np.asarray(arrays[key]))
        obj._loaded()
        return obj

    def _loaded(self) -> None:
        """Hook: derive cached quantities from the stored state (after fit and load)."""

    def refit(self, X: NDArray[np.float64], n_iter: int) -> None:
        """Warm start: continue from the current state on a new complete tensor ``X`` for
        about ``n_iter`` iterations (EM's inner step). The default fits again from scratch;
        models with a cheaper warm start override it. The state stays in float64 (no cast);
        cached quantities are refreshed."""
        self._fit(X, None, None)
        self._loaded()

    def _check_fitted(self) -> None:
        if not hasattr(self, "shape_"):
            raise NotFittedError(f"{type(self).__name__} is not fitted")


#: parameters stored under an older name (materials written before the rename still load)
_RENAMED = {"n_iter": "max_iter"}


def _cast(a: NDArray[Any], dt: type[np.floating[Any]]) -> NDArray[Any]:
    a = np.asarray(a)
    if np.issubdtype(a.dtype, np.floating):
        return np.ascontiguousarray(a, dtype=dt)
    return a


def observed_error(
    X: NDArray[np.float64], Xh: NDArray[np.float64], mask: NDArray[np.bool_] | None
) -> float:
    """Relative residual ‖M⊙(X − X̃)‖ / ‖M⊙X‖ (all entries when ``mask`` is None)."""
    if mask is None:
        num = float(np.sum((X - Xh) ** 2))
        den = float(np.sum(X**2))
    else:
        num = float(np.sum(((X - Xh) ** 2)[mask]))
        den = float(np.sum(X[mask] ** 2))
    return float(np.sqrt(num / den)) if den > 0 else float(np.sqrt(num))


def as_generator(seed: int | None) -> np.random.Generator:
    return np.random.default_rng(seed)
