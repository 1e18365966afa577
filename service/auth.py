"""Bearer-token authentication. Every route declares the scope it needs."""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.deps import ServicesDep
from storage import tokens as tokrepo
from storage.models import Token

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
        return tok

    dep.__name__ = f"require_{scope}"
    return dep


ReadToken = Annotated[Token, Depends(require("read"))]
UploadToken = Annotated[Token, Depends(require("upload"))]
AdminToken = Annotated[Token, Depends(require("admin"))]
