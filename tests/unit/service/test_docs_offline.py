"""/docs (Swagger UI) and /redoc load every asset from the service itself, none from a CDN."""

from __future__ import annotations

import asyncio
import concurrent.futures
import re
from pathlib import Path

import httpx
import pytest

from service.app import create_app
from service.settings import Settings

KINDS = {".js": "javascript", ".css": "text/css", ".png": "image/png", ".json": "json"}


def fetch_all(data_dir: Path, paths: list[str]) -> dict[str, httpx.Response]:
    """GET each path from the real app in-process (no lifespan: these routes need no services)."""
    app = create_app(Settings(data_dir=data_dir), executor=False)

    async def run() -> dict[str, httpx.Response]:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app),
                                     base_url="http://matacq.test") as c:
            return {p: await c.get(p) for p in paths}

    # a thread of its own: an earlier test (Playwright's sync API) can leave an event loop
    # running in this one, and asyncio.run() refuses to start inside it
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        return pool.submit(asyncio.run, run()).result()


def referenced_urls(html: str) -> list[str]:
    urls = re.findall(r'(?:src|href|spec-url)="([^"]+)"', html)
    urls += re.findall(r"\burl: '([^']+)'", html)  # the schema Swagger UI loads
    return urls


@pytest.mark.parametrize(("page", "marker"), [("/docs", "SwaggerUIBundle"),
                                              ("/redoc", "Redoc")])
def test_docs_pages_reference_only_local_assets(tmp_path: Path, page: str, marker: str) -> None:
    html = fetch_all(tmp_path, [page])[page]
    assert html.status_code == 200 and html.headers["content-type"].startswith("text/html")
    assert "http://" not in html.text and "https://" not in html.text, (
        "the page loads something from outside the service")
    urls = referenced_urls(html.text)
    assert len(urls) >= 3, urls  # script, stylesheet or favicon, and the schema
    for u in urls:
        assert u.startswith("/") and not u.startswith("//"), u
    got = fetch_all(tmp_path, urls)
    for u, r in got.items():
        assert r.status_code == 200, u
        kind = KINDS[Path(u).suffix]
        assert kind in r.headers["content-type"], (u, r.headers["content-type"])
    scripts = [r.text for u, r in got.items() if u.endswith(".js")]
    assert scripts and marker in scripts[0] and len(scripts[0]) > 500_000  # the real bundle
    assert got["/openapi.json"].json()["info"]["title"] == "matacq"
