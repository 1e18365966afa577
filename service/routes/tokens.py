from __future__ import annotations

from fastapi import APIRouter, Response, status

from service.auth import AdminToken
from service.deps import ServicesDep
from service.inputs import StrictRoute
from service.routes.common import refusal
from service.schemas import TokenCreate, TokenCreated, TokenPublic
from storage import tokens as tokrepo
from storage.errors import NotFound

router = APIRouter(prefix="/v1/tokens", tags=["tokens"], route_class=StrictRoute)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=TokenCreated,
             summary="Create an API token (the secret is shown once)")
def create_token(body: TokenCreate, services: ServicesDep, _: AdminToken) -> TokenCreated:
    with services.db.session() as s:
        tok, secret = tokrepo.create_token(s, body.scopes, body.name)
        return TokenCreated.created(tok, secret)


@router.get("", response_model=list[TokenPublic], summary="List tokens (never their secrets)")
def list_tokens(services: ServicesDep, _: AdminToken) -> list[TokenPublic]:
    with services.db.session() as s:
        return [TokenPublic.of(t) for t in tokrepo.list_tokens(s)]


@router.delete("/{token_id}", status_code=204, summary="Revoke a token",
               responses=refusal(404, "no such token"))
def revoke_token(token_id: str, services: ServicesDep, _: AdminToken) -> Response:
    with services.db.session() as s:
        if not tokrepo.revoke(s, token_id):
            raise NotFound("token", token_id)
    return Response(status_code=204)
