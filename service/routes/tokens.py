from __future__ import annotations

from typing import Any, Literal

from fastapi import APIRouter, HTTPException, Response, status
from pydantic import BaseModel, ConfigDict, Field

from service.auth import AdminToken
from service.deps import ServicesDep
from service.inputs import StrictRoute
from storage import tokens as tokrepo

router = APIRouter(prefix="/v1/tokens", tags=["tokens"], route_class=StrictRoute)


class TokenCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={
        "examples": [{"scopes": ["upload"], "name": "dome rig 2"}]})
    scopes: list[Literal["read", "upload", "admin"]] = Field(min_length=1)
    name: str = Field("", max_length=200)


class TokenPublic(BaseModel):
    id: str
    name: str
    scopes: list[str]
    created_at: str
    last_used_at: str | None = None
    revoked: bool


class TokenCreated(TokenPublic):
    token: str = Field(description="The secret. It is shown only in this answer.")


def _pub(t: Any) -> dict[str, Any]:
    return {"id": t.id, "name": t.name, "scopes": t.scopes, "created_at": t.created_at.isoformat(),
            "last_used_at": t.last_used_at.isoformat() if t.last_used_at else None,
            "revoked": t.revoked}


@router.post("", status_code=status.HTTP_201_CREATED, response_model=TokenCreated,
             summary="Create an API token (the secret is shown once)")
def create_token(body: TokenCreate, services: ServicesDep, _: AdminToken) -> dict[str, Any]:
    with services.db.session() as s:
        tok, secret = tokrepo.create_token(s, body.scopes, body.name)
        return {**_pub(tok), "token": secret}


@router.get("", response_model=list[TokenPublic], summary="List tokens (never their secrets)")
def list_tokens(services: ServicesDep, _: AdminToken) -> list[dict[str, Any]]:
    with services.db.session() as s:
        return [_pub(t) for t in tokrepo.list_tokens(s)]


@router.delete("/{token_id}", status_code=204, summary="Revoke a token",
               responses={404: {"description": "no such token"}})
def revoke_token(token_id: str, services: ServicesDep, _: AdminToken) -> Response:
    with services.db.session() as s:
        if not tokrepo.revoke(s, token_id):
            raise HTTPException(404, f"no token {token_id}")
    return Response(status_code=204)
