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


def test_dashboard_token_from_link_filters_and_fit_reports(embedded: Deployment, page: Any) -> None:
    report = {"model": "microfacet", "warnings": ["held-out relative RMS 0.41 is above 0.25"],
              "heldout": {"per_image": {"rel_rms_median": 0.4125}, "relit": {"rel_rms_median": 0.2}},
              "early_stopping": {"stopped_early": True, "stopped_at": 6, "best_iteration": 4,
                                 "best_heldout_ser": 0.72603}}
    fit = embedded.submit("test.report", params={"model": "microfacet", "result": report})
    other = embedded.submit("test.sleep", params={"steps": 1, "delay": 0.0})
    embedded.wait_state(fit["id"], {"succeeded"})
    embedded.wait_state(other["id"], {"succeeded"})
    page.goto(embedded.base_url + f"/#token={ADMIN}", wait_until="domcontentloaded")
    page.wait_for_function("window.dashboard && window.dashboard.ready", timeout=30_000)
    assert ADMIN not in page.url  # taken out of the address bar (and history) at once
    assert page.evaluate("localStorage.getItem('matacq-token')") == ADMIN
    row = f"#jobs tr[data-id='{fit['id']}']"
    page.wait_for_selector(row, timeout=30_000)
    assert page.text_content(f"{row} td.model") == "microfacet"
    assert page.text_content(f"{row} td.heldout") == "41.3 %"
    assert page.text_content(f"{row} td.relit") == "20.0 %"
    assert page.get_attribute(f"{row} td.warn", "title") == report["warnings"][0]
    assert page.get_attribute(f"{row} td.heldout", "title") == (
        "stopped early at iteration 6: kept iteration 4 (held-out SER 0.726)")
    page.select_option("#filter-kind", "test.report")
    page.wait_for_function("[...document.querySelectorAll('#jobs tbody tr')].every("
                           "r => r.dataset.kind === 'test.report')")
    assert page.locator(f"#jobs tr[data-id='{other['id']}']").count() == 0
    page.select_option("#filter-kind", "")
    page.wait_for_selector(f"#jobs tr[data-id='{other['id']}']")


def test_dashboard_says_when_the_token_is_wrong(embedded: Deployment, page: Any) -> None:
    page.goto(embedded.base_url + "/dashboard/", wait_until="domcontentloaded")
    page.evaluate("localStorage.clear()")
    page.fill("#token", "mtq_wrong")
    page.click("button[type=submit]")
    page.wait_for_function("document.querySelector('#status').textContent.startsWith('401')",
                           timeout=30_000)
