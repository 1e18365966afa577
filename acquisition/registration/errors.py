"""The one exception type of the registration pipeline.

Every *expected* failure (bad parameters, a weakly textured object, views that do not
register, a missing scale reference, too few views) raises :class:`RegistrationError` with a
message a rig operator can act on; the job runner turns it into a failed job (no trace).
Anything else escaping :func:`acquisition.registration.register` is a bug.
"""

from __future__ import annotations

from typing import Any


class RegistrationError(ValueError):
    """An expected registration failure.

    ``reason``: a short machine-readable code (``too_few_views``, ``too_few_features``,
    ``views_not_registered``, ``scale_reference_not_found``, ``bad_params``,
    ``bad_input``, ``alignment_failed``, ``geometry_failed``); ``stage``: the pipeline stage;
    ``details``: JSON-able facts (counts, view ids) for the report.
    """

    def __init__(self, message: str, *, reason: str, stage: str = "",
                 details: dict[str, Any] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.reason = reason
        self.stage = stage
        self.details = dict(details or {})

    def to_dict(self) -> dict[str, Any]:
        return {"message": self.message, "reason": self.reason, "stage": self.stage,
                "details": self.details}
