"""The API documentation renders in a real browser that can reach nothing but the service."""

from __future__ import annotations

from typing import Any

import pytest

from tests.integration.conftest import Deployment

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def offline(page: Any, base_url: str) -> list[str]:
    """Let the page reach the service only; record (and refuse) every other request."""
    outside: list[str] = []

    def route(r: Any) -> None:
        if r.request.url.startswith(base_url + "/"):
            r.continue_()
        else:
            outside.append(r.request.url)
            r.abort("internetdisconnected")

    page.route("**/*", route)
    return outside


def test_swagger_ui_renders_the_operations_offline(embedded: Deployment, page: Any) -> None:
    outside = offline(page, embedded.base_url)
    page.goto(embedded.base_url + "/docs", wait_until="domcontentloaded")
    page.wait_for_selector(".opblock", timeout=60_000)
    ops = page.locator(".opblock-summary-path").all_text_contents()
    assert "/healthz" in [o.strip() for o in ops] and len(ops) > 20, ops
    assert page.locator(".swagger-ui .info .title").first.text_content().startswith("matacq")
    page.locator(".opblock-summary", has_text="/healthz").first.click()  # expand, try it out
    page.locator(".try-out__btn").first.click()
    page.locator(".btn.execute").first.click()
    page.wait_for_selector(".live-responses-table tbody .response-col_status", timeout=30_000)
    assert "200" in page.locator(".live-responses-table tbody .response-col_status").first.text_content()
    assert outside == []


def test_redoc_renders_offline(embedded: Deployment, page: Any) -> None:
    outside = offline(page, embedded.base_url)
    refused: list[str] = []
    page.on("console", lambda m: refused.append(m.text) if "Content Security" in m.text else None)
    page.goto(embedded.base_url + "/redoc", wait_until="domcontentloaded")
    page.wait_for_selector("[data-section-id^='tag/']", timeout=60_000)
    assert "matacq" in page.locator("h1").first.text_content()
    assert page.get_by_text("/healthz").count() >= 1
    assert outside == []
    # the page's policy stops ReDoc's one outside request, its attribution logo, and only it
    assert all("cdn.redoc.ly/redoc/logo-mini.svg" in m for m in refused), refused
