"""Named dependencies: a route's signature lists exactly what it needs."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from typing import Annotated, Any, TypeVar

import anyio
import anyio.to_thread
from fastapi import Depends, Path, Query, Request
from sqlalchemy.orm import Session

from service.services import Services

T = TypeVar("T")


def get_services(request: Request) -> Services:
    return request.app.state.services  # type: ignore[no-any-return]


ServicesDep = Annotated[Services, Depends(get_services)]


def get_session(services: ServicesDep) -> Iterator[Session]:
    with services.db.session() as s:
        yield s


SessionDep = Annotated[Session, Depends(get_session)]


# --- bounded integers: a number the database columns cannot hold is the client's 422 -------
# (SQLite stores 64-bit integers; PostgreSQL's ids and versions are 32-bit `integer`s)

INT32_MAX = 2**31 - 1
INT64_MAX = 2**63 - 1

#: A row id or version in a path (a 32-bit ``integer`` column).
DbId = Annotated[int, Path(ge=1, le=INT32_MAX, description="a positive 32-bit integer")]
#: Paging.
Limit = Annotated[int, Query(ge=1, le=500)]
Offset = Annotated[int, Query(ge=0, le=INT32_MAX)]


# --- heavy request work runs off the event loop, in a pool of its own ------------------------

_heavy: anyio.CapacityLimiter | None = None


async def run_heavy(fn: Callable[..., T], *args: Any) -> T:
    """Run CPU-heavy request work (manifest checks, big inserts) in a worker thread.

    At most two run at once, in threads of their own: however many large manifests arrive,
    the event loop and the threads that ``/healthz`` and the other routes use stay free."""
    global _heavy
    if _heavy is None:
        _heavy = anyio.CapacityLimiter(2)
    return await anyio.to_thread.run_sync(functools.partial(fn, *args), limiter=_heavy)
