"""The API's shapes live in ``service/schemas.py`` only, and its enums reach the OpenAPI."""

from __future__ import annotations

import ast
import importlib
import inspect
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from service.app import openapi_schema
from storage.models import CaptureState, ErrorKind, FileState, JobState

ROUTES = Path(__file__).resolve().parents[3] / "service" / "routes"
ROUTE_MODULES = sorted(p.stem for p in ROUTES.glob("*.py") if p.stem != "__init__")


def _base_name(node: ast.expr) -> str:
    return node.attr if isinstance(node, ast.Attribute) else getattr(node, "id", "")


@pytest.mark.parametrize("name", ROUTE_MODULES)
def test_no_route_module_defines_a_schema(name: str) -> None:
    """"Schemas in one module": a route defines no pydantic model (not even inside a
    function), and every model it holds comes from outside ``service/routes``."""
    tree = ast.parse((ROUTES / f"{name}.py").read_text())
    defined = [n.name for n in ast.walk(tree) if isinstance(n, ast.ClassDef)
               and any(_base_name(b) in {"BaseModel", "RootModel"} for b in n.bases)]
    assert not defined, f"service/routes/{name}.py defines {defined}: move them to service/schemas.py"
    mod = importlib.import_module(f"service.routes.{name}")
    borrowed = [f"{v.__module__}.{v.__name__}" for v in vars(mod).values()
                if inspect.isclass(v) and issubclass(v, BaseModel)
                and v.__module__.startswith("service.routes")]
    assert not borrowed, f"service/routes/{name}.py uses schemas of another route: {borrowed}"


def test_route_modules_answer_with_schemas() -> None:
    """The check above looks at modules that really use models (it would pass vacuously if
    the routes had none); they come from ``service.schemas`` (the error body, from
    ``service.errors``, next to the handlers that write it)."""
    from service.routes import captures, jobs, materials, tokens

    for mod in (captures, jobs, materials, tokens):
        models = [v for v in vars(mod).values() if inspect.isclass(v) and issubclass(v, BaseModel)]
        assert any(m.__module__ == "service.schemas" for m in models), mod.__name__
        assert {m.__module__ for m in models if m.__module__.startswith("service.")} <= {
            "service.schemas", "service.errors"}, mod.__name__


@pytest.fixture(scope="module")
def spec() -> dict[str, Any]:
    return openapi_schema()


@pytest.mark.parametrize(("enum", "where"), [
    (JobState, [("JobPublic", "state")]),
    (ErrorKind, [("JobPublic", "error_kind")]),
    (CaptureState, [("CapturePublic", "state")]),
    (FileState, [("FilePublic", "state")]),
])
def test_states_are_enums_in_the_openapi(spec: dict[str, Any], enum: type[JobState],
                                         where: list[tuple[str, str]]) -> None:
    comps = spec["components"]["schemas"]
    assert comps[enum.__name__]["type"] == "string"
    assert comps[enum.__name__]["enum"] == [m.value for m in enum]
    ref = f"#/components/schemas/{enum.__name__}"
    for model, field in where:
        prop = comps[model]["properties"][field]
        refs = [prop.get("$ref")] + [a.get("$ref") for a in prop.get("anyOf", [])]
        assert ref in refs, (model, field, prop)


def test_job_list_filters_by_the_job_state_enum(spec: dict[str, Any]) -> None:
    params = {p["name"]: p for p in spec["paths"]["/v1/jobs"]["get"]["parameters"]}
    schema = params["state"]["schema"]
    assert {"$ref": "#/components/schemas/JobState"} in schema["anyOf"], schema
