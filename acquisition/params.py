"""Stage options as typed records.

Each stage's options are one pydantic model (:class:`StageParams` subclass): the same class
is the job's params record (built with :meth:`StageParams.from_params` from the job row),
a field of the commit body (so a wrong option is a 422 at ``POST …/commit``, not a job
failure after SfM) and the OpenAPI schema (descriptions, ranges, enums). The models are
strict: an integer option takes a JSON integer (not ``"512"``, ``512.0`` or ``true``), a
number takes an integer or a float (finite), a flag takes ``true``/``false``, and an
unknown option is refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Self

from pydantic import BaseModel, ConfigDict, ValidationError


class StageParams(BaseModel):
    """Base of every stage's options: strict, frozen, no unknown keys, no NaN/Infinity."""

    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)

    #: What an error message calls one option ("registration parameter", "extract option").
    label: ClassVar[str] = "option"

    @classmethod
    def from_params(cls, params: Mapping[str, Any] | None) -> Self:
        """From a job's params dict; unknown keys and wrong values raise ValueError with
        one sentence per bad option, each naming it."""
        try:
            return cls.model_validate(dict(params or {}))
        except ValidationError as exc:
            raise ValueError(cls.describe(exc)) from None

    @classmethod
    def describe(cls, exc: ValidationError) -> str:
        unknown, bad = [], []
        for e in exc.errors(include_url=False):
            name = ".".join(str(p) for p in e["loc"])
            if e["type"] == "extra_forbidden":
                unknown.append(name)
            elif name:
                bad.append(f"{name!r}: {e['msg'].lower()}, got {e['input']!r}")
            else:  # a check across options: its message names them
                bad.append(str(e["msg"]).removeprefix("Value error, "))
        parts = []
        if unknown:
            parts.append(f"unknown {cls.label}(s) {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(sorted(cls.model_fields))}")
        if bad:
            parts.append(f"invalid {cls.label}(s): " + "; ".join(bad))
        return "; ".join(parts)

    def to_params(self) -> dict[str, Any]:
        """Every option, JSON-able (``from_params(to_params())`` is the same record)."""
        return self.model_dump(mode="json")

    def to_dict(self) -> dict[str, Any]:
        return self.to_params()
