"""The one error a storage lookup raises when the row it names does not exist."""

from __future__ import annotations


class NotFound(LookupError):
    """No ``kind`` with ``key`` (``NotFound("job", "5f0c…")`` says "no job 5f0c…").

    The API answers it with 404 and this message (``service/errors.py``); a route that
    resolves ids from a request *body* turns it into its own refusal (a 422)."""

    def __init__(self, kind: str, key: object, message: str | None = None) -> None:
        super().__init__(message or f"no {kind} {key}")
        self.kind = kind
        self.key = key

    def __str__(self) -> str:
        return str(self.args[0])


__all__ = ["NotFound"]
