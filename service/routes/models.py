"""``GET /v1/models``: the fit models a request may name, read from ``fitting.registry``."""

from __future__ import annotations

import functools
import typing
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter
from pydantic import ConfigDict, create_model

from service.auth import ReadToken
from service.inputs import StrictRoute
from service.schemas import JsonObject, ModelPublic

if TYPE_CHECKING:
    from fitting.registry import ModelEntry

router = APIRouter(prefix="/v1/models", tags=["models"], route_class=StrictRoute)


def _params_schema(entry: ModelEntry) -> JsonObject:
    """JSON Schema of ``entry``'s hyper-parameters, from its constructor's annotations."""
    hints = typing.get_type_hints(entry.cls.__init__)  # type: ignore[misc]
    defaults = entry.param_defaults()
    # field name → (annotation, default): the annotations are the constructor's, any type
    fields: dict[str, tuple[Any, object]] = {k: (hints.get(k, Any), defaults[k])
                                             for k in entry.params}
    # (mypy matches ``**fields`` against create_model's ``__config__``-style options too)
    model = create_model(f"{entry.cls.__name__}Params", __config__=ConfigDict(  # type: ignore[call-overload]
        extra="forbid", arbitrary_types_allowed=True), **fields)
    schema = model.model_json_schema()
    schema.pop("title", None)
    for name, prop in schema.get("properties", {}).items():
        prop.pop("title", None)
        bounds = entry.param_bounds.get(name)
        if bounds:  # a nullable number (`anyOf`): the bounds go on its number branch
            branches = [b for b in prop.get("anyOf", [prop]) if b.get("type") == "number"]
            for b in branches:
                b.update(bounds)
    return schema


@functools.cache
def models_public() -> tuple[ModelPublic, ...]:
    """Every registered model (the registry is fixed for the life of the process)."""
    from fitting import registry  # numba, scipy: loaded when first asked

    return tuple(ModelPublic(name=e.name, summary=e.summary, consumes=e.consumes,
                             needs=sorted(e.needs), params=_params_schema(e))
                 for e in registry.MODELS.values())


@router.get("", response_model=list[ModelPublic],
            summary="The fit models, what each consumes and needs, and its parameters")
def list_models(_: ReadToken) -> list[ModelPublic]:
    return list(models_public())
