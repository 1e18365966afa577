"""API tokens: random secrets shown once, stored as sha256, with scopes.

Scopes nest: ``admin`` ⊇ ``upload`` ⊇ ``read``. A secret is 32 random bytes,
so a plain sha256 is a safe verifier (no password stretching needed).
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import secrets
from collections.abc import Iterable

from sqlalchemy import func, or_, select, update
from sqlalchemy.orm import Session

from storage.models import SCOPES, Token, utcnow

PREFIX = "mtq_"
_RANK = {s: i for i, s in enumerate(SCOPES)}


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def grants(scopes: Iterable[str], needed: str) -> bool:
    have = [_RANK[s] for s in scopes if s in _RANK]
    return bool(have) and max(have) >= _RANK[needed]


def create_token(session: Session, scopes: Iterable[str], name: str = "",
                 secret: str | None = None) -> tuple[Token, str]:
    wanted = set(scopes)
    if not wanted or not wanted <= set(_RANK):
        raise ValueError(f"scopes must be among {list(SCOPES)}, got {sorted(wanted)}")
    scope_list = sorted(wanted, key=_RANK.__getitem__)
    secret = secret or PREFIX + secrets.token_urlsafe(32)
    tok = Token(name=name, secret_sha256=hash_secret(secret), scopes=scope_list)
    session.add(tok)
    session.flush()
    return tok, secret


def ensure_token(session: Session, secret: str, scopes: Iterable[str], name: str) -> Token:
    existing = session.scalar(select(Token).where(Token.secret_sha256 == hash_secret(secret)))
    if existing is not None:
        return existing
    return create_token(session, scopes, name, secret)[0]


#: ``last_used_at`` is written at most once per this many seconds per token
LAST_USED_RESOLUTION_S = 60.0


def verify(session: Session, secret: str) -> Token | None:
    """The live token with this secret, or None. Only reads: see :func:`touch`."""
    digest = hash_secret(secret)
    tok = session.scalar(select(Token).where(Token.secret_sha256 == digest))
    if tok is None or tok.revoked or not hmac.compare_digest(tok.secret_sha256, digest):
        return None
    return tok


def touch(session: Session, token_id: str, resolution_s: float = LAST_USED_RESOLUTION_S) -> bool:
    """Record a use of the token, unless one was recorded less than ``resolution_s`` ago
    (a busy client then costs no write per request). Returns whether a row was written."""
    now = utcnow()
    stale = now - dt.timedelta(seconds=resolution_s)
    res = session.execute(update(Token).where(
        Token.id == token_id, or_(Token.last_used_at.is_(None), Token.last_used_at < stale))
        .values(last_used_at=now))
    return res.rowcount == 1  # type: ignore[attr-defined]


def count(session: Session) -> int:
    return int(session.scalar(select(func.count()).select_from(Token)) or 0)


def list_tokens(session: Session) -> list[Token]:
    return list(session.scalars(select(Token).order_by(Token.created_at)))


def revoke(session: Session, token_id: str) -> bool:
    res = session.execute(update(Token).where(Token.id == token_id).values(revoked=True))
    return res.rowcount == 1  # type: ignore[attr-defined]
