"""``GET /v1/models`` lists every registered fit model with the JSON Schema of its params."""

from __future__ import annotations

import jsonschema
import pytest

from fitting import registry
from tests.integration.conftest import Deployment


def test_models_lists_the_registry_with_param_schemas(embedded: Deployment) -> None:
    with embedded.client(token=None) as c:
        assert c.get("/v1/models").status_code == 401
    with embedded.client() as c:
        r = c.get("/v1/models")
    assert r.status_code == 200, r.text
    models = {m["name"]: m for m in r.json()}
    assert list(models) == registry.model_names()
    assert models["microfacet"]["consumes"] == "samples"
    assert models["halfdiff"]["consumes"] == "dense" and models["halfdiff"]["needs"] == ["directions"]
    for name, m in models.items():
        schema = m["params"]
        jsonschema.Draft202012Validator.check_schema(schema)
        props = schema["properties"]
        assert list(props) == registry.entry(name).params
        defaults = {k: p["default"] for k, p in props.items()}
        jsonschema.validate(defaults, schema)  # the defaults are valid params
        registry.check_params(name, defaults)  # ... and the model agrees
        assert not schema["additionalProperties"]
    ssf = models["ssf"]["params"]["properties"]
    assert ssf["components"] == {"default": 4, "type": "integer"}  # the fit job's default
    for name in ("pca", "tucker", "cp", "cta", "std", "wcp", "wtucker", "em", "halfdiff",
                 "ssf-complete"):  # the size budget: the default of every dense model
        ratio = models[name]["params"]["properties"]["ratio"]
        assert ratio["default"] == 1 / 16, name
        number = next(b for b in ratio["anyOf"] if b.get("type") == "number")
        assert number["exclusiveMinimum"] == 0 and number["maximum"] == 1, name
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({"ratio": 1.5}, models[name]["params"])
    rr = models["microfacet"]["params"]["properties"]["roughness_range"]
    assert rr["default"] == [0.1, 1.0] and rr["minItems"] == rr["maxItems"] == 2
