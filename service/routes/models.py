"""``GET /v1/models``: the fit models a request may name, read from ``fitting.registry``."""

from __future__ import annotations

import functools
import typing
from typing import Any, Literal

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field, create_model

from service.auth import ReadToken
from service.inputs import StrictRoute

router = APIRouter(prefix="/v1/models", tags=["models"], route_class=StrictRoute)


class ModelPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "name": "ssf", "summary": "Sum of separable functions fitted to irregular samples "
        "(ALGORITHMS.md §2).", "consumes": "samples", "needs": [],
        "params": {"type": "object", "additionalProperties": False, "properties": {
            "components": {"type": "integer", "default": 4}}}}]})

    name: str
    summary: str = Field(description="The first line of the model's documentation")
    consumes: Literal["samples", "dense"] = Field(description=(
        "What the model is fitted to: the irregular samples (every rig) or the dense "
        "(view, light, texel, channel) tensor (rigs with fixed cameras and lights)"))
    needs: list[str] = Field(description=(
        "Extra data the fit job gives the model (`directions`: the capture's local view and "
        "light directions)"))
    params: dict[str, Any] = Field(description=(
        "JSON Schema of the model's `params` (a fit request's), with the defaults a fit uses"))


def _params_schema(entry: Any) -> dict[str, Any]:
    """JSON Schema of ``entry``'s hyper-parameters, from its constructor's annotations."""
    hints = typing.get_type_hints(entry.cls.__init__)
    defaults = entry.param_defaults()
    fields: dict[str, Any] = {k: (hints.get(k, Any), defaults[k]) for k in entry.params}
    model = create_model(f"{entry.cls.__name__}Params", __config__=ConfigDict(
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
