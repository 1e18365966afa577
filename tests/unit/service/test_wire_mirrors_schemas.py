"""``service/wire.py`` mirrors the server's response models for the client (which does not
import the server): each TypedDict must name exactly the fields its model puts on the wire,
so a field added to, renamed in or dropped from a schema fails here instead of drifting."""

from __future__ import annotations

import re
from typing import is_typeddict

import pytest
from pydantic import BaseModel

import service.errors as errors
import service.schemas as schemas
import service.wire as wire

MIRRORS = [obj for obj in vars(wire).values()
           if isinstance(obj, type) and is_typeddict(obj) and obj.__module__ == wire.__name__]


def _model_of(td: type) -> type[BaseModel]:
    m = re.match(r"\s*``(\w+)``", td.__doc__ or "") or re.search(r"\(``(\w+)``\)", td.__doc__ or "")
    assert m, f"{td.__name__}'s docstring does not name the model it mirrors (``Name``)"
    model = getattr(schemas, m.group(1), None) or getattr(errors, m.group(1), None)
    assert isinstance(model, type) and issubclass(model, BaseModel), \
        f"{td.__name__} mirrors {m.group(1)}, which is no response model"
    return model


def test_every_mirror_names_its_model() -> None:
    assert len(MIRRORS) >= 10, [t.__name__ for t in MIRRORS]
    for td in MIRRORS:
        _model_of(td)


@pytest.mark.parametrize("td", MIRRORS, ids=lambda t: t.__name__)
def test_mirror_has_the_models_wire_fields(td: type) -> None:
    model = _model_of(td)
    wire_fields = {f.serialization_alias or f.alias or name
                   for name, f in model.model_fields.items() if not f.exclude}
    mirrored = set(td.__required_keys__) | set(td.__optional_keys__)  # type: ignore[attr-defined]
    assert mirrored == wire_fields, (
        f"{td.__name__} vs {model.__name__}: only in the client {sorted(mirrored - wire_fields)}, "
        f"only on the wire {sorted(wire_fields - mirrored)}")
