"""The live dashboard in a real browser: jobs appear and change state as they run."""

from __future__ import annotations

from typing import Any

import pytest

from tests.integration.conftest import ADMIN, Deployment

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_dashboard_shows_jobs_live(embedded: Deployment, page: Any, tmp_path: Any) -> None:
    page.goto(embedded.base_url + "/", wait_until="domcontentloaded")
    assert page.url.endswith("/dashboard/")
    page.fill("#token", ADMIN)
    page.click("button[type=submit]")
    page.wait_for_function("window.dashboard && window.dashboard.ready", timeout=30_000)
    job = embedded.submit("test.sleep", params={"steps": 8, "delay": 0.25, "force": True})
    row = f"#jobs tr[data-id='{job['id']}']"
    page.wait_for_selector(row, timeout=30_000)
    page.wait_for_selector(f"{row}[data-state='running']", timeout=30_000)
    page.wait_for_selector(f"{row}[data-state='succeeded']", timeout=60_000)
    assert page.text_content("#status") == "live"
    page.click(row)
    page.wait_for_selector("#detail:not([hidden])")
    assert '"steps": 8' in page.text_content("#detail-body")
    page.screenshot(path=str(tmp_path / "dashboard.png"))


def test_dashboard_says_when_the_token_is_wrong(embedded: Deployment, page: Any) -> None:
    page.goto(embedded.base_url + "/dashboard/", wait_until="domcontentloaded")
    page.evaluate("localStorage.clear()")
    page.fill("#token", "mtq_wrong")
    page.click("button[type=submit]")
    page.wait_for_function("document.querySelector('#status').textContent.startsWith('401')",
                           timeout=30_000)
