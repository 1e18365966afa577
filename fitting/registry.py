"""Every material model a fit can name, with what it consumes and what it needs.

Two families share one interface (:mod:`fitting.base`):

- ``consumes="samples"``: fitted to the irregular samples themselves
  (``fit(samples, n_texels=…, callback=…, eval_set=…, backend=…, threads=…)``, then
  ``predict(texel, wi, wo)``); a ``chunked`` one also takes a sequence of chunk handles
  with ``map_chunks`` and resumes from a checkpoint (``warm_start``);
- ``consumes="dense"``: fitted to a dense ``X[view, light, texel, channel]`` with a mask
  (``fit(X, mask=…, callback=…)``, then ``decompress()``); one that ``needs`` directions
  takes the local view and light directions of the capture through its
  ``directions_params(wo, wi)``, and a model that cannot fit missing entries is wrapped in
  EM when the tensor has gaps (:func:`make_dense`).

Usage::

    check_params("microfacet", {"roughness_range": [0.1, 1]})   # InvalidParams or None
    model = make_model("ssf", {"components": 4})                 # job defaults filled in
    again = load_model("ssf", model.to_arrays(), stored_params(model))

Kernel backend and threads: a model of the samples takes ``backend=`` and ``threads=`` in
``fit``; ``with execution(backend, threads):`` sets them for whatever runs in the context
(a dense model that fits an SSF inside). ``available_backends()`` lists what this process
can run.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from fitting.base import InvalidParams, param_names
from fitting.microfacet import Microfacet
from fitting.ssf import SSF
from fitting.ssf.kernels import available_backends, execution
from fitting.tensor import EM
from fitting.tensor import REGISTRY as TENSOR_MODELS
from fitting.tensor.budget import Estimate

Consumes = Literal["samples", "dense"]


class UnknownModel(InvalidParams):
    """A model name the registry does not have (``param`` is ``"model"``)."""


@dataclass(frozen=True)
class ModelEntry:
    """One registered model."""

    name: str
    cls: type
    #: what ``fit`` takes: the irregular samples or the dense tensor
    consumes: Consumes
    #: extra data the fit must be given ("directions": local view and light directions)
    needs: frozenset[str] = frozenset()
    #: fits from chunk handles through a mapper and resumes from a checkpoint
    chunked: bool = False
    #: what a fit of a capture uses unless the request says otherwise
    defaults: Mapping[str, Any] = field(default_factory=dict)

    @property
    def params(self) -> list[str]:
        """The hyper-parameters the model takes (its constructor's arguments)."""
        return param_names(self.cls)

    @property
    def summary(self) -> str:
        """The first line of the model's docstring."""
        return (inspect.getdoc(self.cls) or "").split("\n", 1)[0]

    @property
    def param_bounds(self) -> dict[str, dict[str, float]]:
        """JSON Schema bounds of the parameters that have them (the budget ``ratio``)."""
        bounds = getattr(self.cls, "param_bounds", {})
        return {k: dict(v) for k, v in bounds.items() if k in self.params}

    def param_defaults(self) -> dict[str, Any]:
        """Every hyper-parameter with the value a fit uses when the request omits it."""
        sig = inspect.signature(self.cls.__init__)  # type: ignore[misc]
        out = {k: sig.parameters[k].default for k in self.params}
        return {**out, **self.defaults}


#: What a capture's ``ssf`` fit uses unless the request says otherwise. Captures see each
#: texel from few directions, so the non-local spatial term and angular smoothness matter:
#: on the tiny synthetic dome (7 samples/texel) they took the held-out SER from 0.38 to
#: 0.15, on the planar one (22 samples/texel) from 0.24 to 0.17.
#:
#: ``anisotropic``: a capture's texels carry a tangent (the atlas's ∂p/∂u, the frame the
#: samples' directions are in and the viewer shades with), and real materials are often
#: anisotropic (brushed metal). An isotropic SSF cannot represent a lobe that depends on
#: φh, and where a capture has few distinct direction pairs (the planar rig: every texel
#: sees the same ~29 (ωi, ωo), one per image) it fits that dependence into its
#: (θh, θd, φd) coordinates instead: on the tiny planar capture (seed 1, 3 136 texels,
#: 28.5 samples each) train SER 0.075, below the 0.33 of the true BRDF averaged over φh,
#: and held-out SER 0.69 (the held-out image that looks along the brushed metal's wide
#: α_y lobe: 0.72), worse than that isotropic average (0.48). With φh: held-out 0.058 on
#: the planar capture; dome 0.342 → 0.345, coaxial 0.269 → 0.270 (their registered atlases'
#: tangents vary by chart, so φh adds little there, and costs nothing measurable).
#: ``knots`` then takes four counts (θh, θd, φd, φh).
SSF_DEFAULTS: Mapping[str, Any] = {"components": 4, "lambda_spatial": 1.0,
                                   "lambda_angular": 0.1, "anisotropic": True, "seed": 0}

MODELS: dict[str, ModelEntry] = {
    "microfacet": ModelEntry("microfacet", Microfacet, "samples"),
    "ssf": ModelEntry("ssf", SSF, "samples", chunked=True, defaults=SSF_DEFAULTS),
    **{name: ModelEntry(name, cls, "dense",
                        needs=frozenset({"directions"}) if hasattr(cls, "directions_params")
                        else frozenset())
       for name, cls in sorted(TENSOR_MODELS.items())},
}


def model_names() -> list[str]:
    """The registered names: the sample models first, then the dense ones."""
    return list(MODELS)


def entry(name: Any) -> ModelEntry:
    """The registered model ``name``; :class:`UnknownModel` lists the known ones."""
    if not isinstance(name, str) or name not in MODELS:
        raise UnknownModel(f"unknown model {name!r}; known: {model_names()}", "model")
    return MODELS[name]


def make_model(name: str, params: Mapping[str, Any]) -> Any:
    """An unfitted model ``name`` with ``params`` over the registry's defaults.

    Raises :class:`InvalidParams`: ``param`` names the offending parameter where known
    (an unknown parameter's message lists the valid ones)."""
    e = entry(name)
    if not isinstance(params, Mapping):
        raise InvalidParams(f"params of model {name!r} must be an object", "params")
    valid = e.params
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise InvalidParams(f"model {name!r} takes no parameter {', '.join(map(repr, unknown))}; "
                            f"valid parameters: {valid}", unknown[0])
    try:
        model = e.cls(**{**e.defaults, **params})
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InvalidParams):
            raise
        raise InvalidParams(f"bad parameters for model {name!r}: {exc}") from None
    return model


def check_params(name: str, params: Mapping[str, Any]) -> None:
    """Raise :class:`InvalidParams` when model ``name`` cannot fit with ``params``: an
    unknown name or parameter, or a value the model's own validation refuses."""
    model = make_model(name, params)
    try:
        model.check_params()
    except InvalidParams as exc:
        raise InvalidParams(f"model {name!r}: {exc}", exc.param) from None
    except (TypeError, ValueError) as exc:
        raise InvalidParams(f"model {name!r}: {exc}") from None


def make_dense(name: str, params: Mapping[str, Any], *, complete: bool,
               directions: tuple[Any, Any] | None = None) -> tuple[Any, bool]:
    """The dense model ``name`` to fit to a capture's tensor, and whether it was wrapped in
    EM (a compression model on a tensor with gaps: ``complete`` is False; EM on the model's
    ``em_defaults``, e.g. ``pca``'s one iteration).

    ``directions`` are the capture's local ``(wo[view, texel], wi[light, texel])``; a model
    that needs them and was not given ``wo`` in ``params`` gets them through its
    ``directions_params``."""
    e = entry(name)
    if e.consumes != "dense":
        raise InvalidParams(f"model {name!r} fits the irregular samples, not a dense tensor",
                            "model")
    spec = dict(params)
    if "directions" in e.needs and "wo" not in spec and directions is not None:
        spec.update(e.cls.directions_params(*directions))  # type: ignore[attr-defined]
    if not complete and not e.cls.handles_missing:  # type: ignore[attr-defined]
        em_params = dict(e.cls.em_defaults)  # type: ignore[attr-defined]
        return EM(inner=name, inner_params=dict(params), **em_params), True
    return make_model(name, spec), False


def estimate(name: str, params: Mapping[str, Any], shape: tuple[int, ...], *,
             complete: bool = False) -> Estimate | None:
    """Peak memory and package size of fitting dense model ``name`` with ``params`` to a
    tensor of ``shape`` (``(views, lights, texels, channels)``), from the shape alone
    (:mod:`fitting.tensor.budget`); as :func:`make_dense` builds it (a compression model on
    a tensor with gaps, ``complete`` False, inside EM). None for a model of the samples.
    Raises :class:`InvalidParams` as :func:`make_model` does."""
    e = entry(name)
    if e.consumes != "dense":
        return None
    model, _wrapped = make_dense(name, params, complete=complete)
    try:
        return model.estimate(tuple(int(s) for s in shape))
    except InvalidParams:
        raise
    except (TypeError, ValueError) as exc:
        raise InvalidParams(f"model {name!r}: {exc}") from None


def stored_params(model: Any) -> dict[str, Any]:
    """``get_params()`` without the parameters the model stores among its arrays
    (``array_params``), as a material's metadata keeps them."""
    skip = set(getattr(model, "array_params", ()))
    return {k: v for k, v in model.get_params().items() if k not in skip}


def load_model(name: str, arrays: Mapping[str, Any], params: Mapping[str, Any]) -> Any:
    """A fitted model from its ``to_arrays()`` and :func:`stored_params`."""
    return entry(name).cls.from_arrays(dict(arrays), dict(params))  # type: ignore[attr-defined]


__all__ = ["MODELS", "SSF_DEFAULTS", "Estimate", "InvalidParams", "ModelEntry", "UnknownModel",
           "available_backends", "check_params", "entry", "estimate", "execution", "load_model",
           "make_dense", "make_model", "model_names", "stored_params"]
