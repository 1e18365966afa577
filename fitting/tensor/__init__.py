"""Dense tensor completion and compression (ALGORITHMS.md §3–4).

Every model follows :class:`~fitting.tensor.base.TensorModel` (``fit``,
``decompress``, ``decompress_at``, ``nbytes``, ``to_arrays``/``from_arrays``,
``get_params``). The registry maps model names to classes so the job layer can
build a model from plain data::

    model = make_model({"model": "tucker", "ranks": [8, 8, 16, 3]}).fit(X)
    spec = model_spec(model)                  # {"model": "tucker", **params}
    again = load_model(model.to_arrays(), spec)

Names: ``pca``, ``tucker``, ``cp``, ``cta``, ``kcta``, ``std`` (compression,
complete tensors); ``wcp``, ``wtucker``, ``halrtc``, ``em``, ``em-tucker``,
``em-cp``, ``halfdiff``, ``ssf-complete`` (completion, accept ``mask``).
"""

from __future__ import annotations

from typing import Any

from numpy.typing import NDArray

from .angular import HalfDiffCompletion
from .base import NotFittedError, TensorModel
from .clustered import CTA, KCTA
from .completion import EM, EMCP, EMTucker, HaLRTC, WeightedCP, WeightedTucker
from .cp import CP
from .pca import PCA
from .sparse import STD
from .ssfcomplete import SSFCompletion
from .tucker import Tucker

REGISTRY: dict[str, type[TensorModel]] = {
    cls.name: cls
    for cls in (
        PCA, Tucker, CP, CTA, KCTA, STD,
        WeightedCP, WeightedTucker, HaLRTC, EM, EMTucker, EMCP, HalfDiffCompletion,
        SSFCompletion,
    )
}


def _lookup(spec: dict[str, Any]) -> tuple[type[TensorModel], dict[str, Any]]:
    if "model" not in spec:
        raise ValueError(f"model spec needs a 'model' name; known: {sorted(REGISTRY)}")
    name = spec["model"]
    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r}; known: {sorted(REGISTRY)}")
    return REGISTRY[name], {k: v for k, v in spec.items() if k != "model"}


def make_model(spec: dict[str, Any]) -> TensorModel:
    """An unfitted model from ``{"model": name, **params}``."""
    cls, params = _lookup(spec)
    try:
        return cls(**params)
    except TypeError as exc:  # unknown or missing parameter names
        raise ValueError(f"bad parameters for model {spec['model']!r}: {exc}") from exc


def model_spec(model: TensorModel) -> dict[str, Any]:
    """``{"model": name, **get_params()}`` — JSON-able, re-runnable."""
    return {"model": model.name, **model.get_params()}


def load_model(arrays: dict[str, NDArray[Any]], spec: dict[str, Any]) -> TensorModel:
    """A fitted model from :meth:`TensorModel.to_arrays` and :func:`model_spec`."""
    cls, params = _lookup(spec)
    return cls.from_arrays(arrays, params)


from_arrays = load_model

__all__ = [
    "CP", "CTA", "EM", "EMCP", "KCTA", "PCA", "REGISTRY", "STD", "EMTucker", "HaLRTC",
    "HalfDiffCompletion", "NotFittedError", "SSFCompletion", "TensorModel", "Tucker", "WeightedCP",
    "WeightedTucker", "from_arrays", "load_model", "make_model", "model_spec",
]
