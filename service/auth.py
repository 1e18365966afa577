"""Bearer-token authentication. Every route declares the scope it needs.

Checking a token only reads the database; its ``last_used_at`` is recorded afterwards,
best-effort and at most once a minute (``storage.tokens.touch``), so a full or read-only
data dir never fails a read request."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.deps import ServicesDep
from storage import tokens as tokrepo
from storage.models import Token, utcnow

log = logging.getLogger("matacq")

bearer = HTTPBearer(auto_error=False, description="An API token: `Authorization: Bearer mtq_…`")


def require(scope: str) -> Callable[..., Token]:
    """A dependency that admits tokens granting ``scope`` (admin ⊇ upload ⊇ read)."""

    def dep(
        request: Request,
        services: ServicesDep,
        creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)],
    ) -> Token:
        if creds is None or not creds.credentials:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "missing bearer token",
                headers={"WWW-Authenticate": "Bearer"},
            )
        with services.db.session() as s:
            tok = tokrepo.verify(s, creds.credentials)
        if tok is None:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "invalid or revoked token",
                headers={"WWW-Authenticate": "Bearer"},
            )
        if not tokrepo.grants(tok.scopes, scope):
            raise HTTPException(
                status.HTTP_403_FORBIDDEN,
                f"this endpoint needs the '{scope}' scope; the token has {tok.scopes}",
            )
        request.state.token = tok
        last = tok.last_used_at
        if last is None or (utcnow() - last).total_seconds() >= tokrepo.LAST_USED_RESOLUTION_S:
            _touch(services, tok.id)
        return tok

    dep.__name__ = f"require_{scope}"
    return dep


def _touch(services: ServicesDep, token_id: str) -> None:
    """Record the token's use; a failed write (full disk, read-only database) is logged,
    never the request's failure."""
    try:
        with services.db.session() as s:
            tokrepo.touch(s, token_id)
    except Exception as exc:
        log.warning("could not record the use of token %s: %s", token_id, exc)


ReadToken = Annotated[Token, Depends(require("read"))]
UploadToken = Annotated[Token, Depends(require("upload"))]
AdminToken = Annotated[Token, Depends(require("admin"))]
