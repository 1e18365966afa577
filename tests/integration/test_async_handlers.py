"""An ``async def`` handler that waits on the database leaves the event loop free.

Each case holds an exclusive lock on the table the handler's database work needs (the real
PostgreSQL server: ``LOCK TABLE … IN ACCESS EXCLUSIVE MODE`` also blocks reads), starts
the request, and asks ``/healthz`` meanwhile: it must answer at once, while the handler
is still waiting; the handler answers once the lock is released. A handler that ran
its query on the event loop would hold ``/healthz`` until then.
(The static side of the rule is ``tests/unit/service/test_service_layers.py``.)"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from service.app import create_app
from service.settings import Settings
from tests.conftest import PgDatabases
from tests.support.captures import tiny_capture

ADMIN = "test-admin-secret"
LOCKED_S = 3.0  # how long the lock is held
PROMPT_S = 1.0  # what /healthz may take meanwhile

Case = Callable[[httpx.AsyncClient, dict[str, Any], dict[str, Any]], Any]


def _patch(c: httpx.AsyncClient, cap: dict[str, Any], _manifest: dict[str, Any]) -> Any:
    f = cap["files"][0]
    data = b"\0" * 10
    return c.patch(f["upload_url"], content=data, headers={
        "Tus-Resumable": "1.0.0", "Upload-Offset": "0",
        "Content-Type": "application/offset+octet-stream",
        "Upload-Checksum": "sha256 " + base64.b64encode(hashlib.sha256(data).digest()).decode()})


CASES: dict[str, tuple[str, Case, int]] = {
    # name: (table locked, request, the status it answers after the lock)
    "create_fit": ("jobs", lambda c, cap, m: c.post(f"/v1/captures/{cap['id']}/fits",
                                                    json={"model": "microfacet"}), 409),
    "commit_capture": ("capture_files", lambda c, cap, m: c.post(
        f"/v1/captures/{cap['id']}/commit", json={"stages": ["validate"]}), 422),
    "tus_patch": ("capture_files", _patch, 204),
    "create_capture": ("captures", lambda c, cap, m: c.post("/v1/captures", json=m), 201),
    "upload_archive": ("captures", lambda c, cap, m: c.post(
        f"/v1/captures/{cap['id']}/archive", content=b"\0" * 1024,
        headers={"Content-Type": "application/x-tar"}), 200),  # an empty tar
}


@pytest.mark.postgres
@pytest.mark.parametrize("case", sorted(CASES))
def test_healthz_answers_while_an_async_handler_waits_on_the_database(
        pg: PgDatabases, tmp_path: Path, case: str) -> None:
    url = pg.get(f"async_{case}")
    table, request, expected = CASES[case]
    manifest = tiny_capture(tmp_path / "cap", n_views=1, n_lights=1)
    app = create_app(Settings(data_dir=tmp_path / "data", database_url=url,  # type: ignore[call-arg]
                              admin_token=ADMIN), executor=False)
    locker = create_engine(url)

    def hold_lock(locked: threading.Event) -> None:
        with locker.connect() as conn, conn.begin():
            conn.execute(text(f"LOCK TABLE {table} IN ACCESS EXCLUSIVE MODE"))
            locked.set()
            time.sleep(LOCKED_S)

    async def main() -> tuple[float, int, bool]:
        async with app.router.lifespan_context(app), httpx.AsyncClient(
                transport=httpx.ASGITransport(app=app), base_url="http://test",
                headers={"Authorization": f"Bearer {ADMIN}"}, timeout=30) as c:
            r = await c.post("/v1/captures", json=manifest)
            assert r.status_code == 201, r.text
            cap = r.json()
            locked = threading.Event()
            holder = threading.Thread(target=hold_lock, args=(locked,))
            holder.start()  # its own thread: a blocked event loop cannot keep it from releasing
            await asyncio.to_thread(locked.wait, 30)
            handler = asyncio.ensure_future(request(c, cap, manifest))
            await asyncio.sleep(0.5)  # it has reached the lock
            t0 = time.monotonic()
            health = await c.get("/healthz")
            took = time.monotonic() - t0
            waiting = not handler.done()
            answer = await handler
            await asyncio.to_thread(holder.join)
            assert health.status_code in (200, 503) and json.loads(health.text)["checks"]
            return took, answer.status_code, waiting

    try:
        took, status, waiting = asyncio.run(main())
    finally:
        locker.dispose()
    assert waiting, f"{case} answered before the lock on {table} was released"
    assert took < PROMPT_S, f"/healthz took {took:.2f} s while {case} waited on {table}"
    assert status == expected
