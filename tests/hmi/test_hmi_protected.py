"""The HMI on a cell whose reads need a token (tests/hmi/protected_sim.py): before login it
asks for a token and makes no request that would be refused (no 401 in the console); after
login the events stream carries the token in its header, results appear live, and the history's
CSV export is fetched with the header and saved from a Blob. No token in any URL."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import expect

from tests.hmi.conftest import PLC, Hmi, run_cycle
from tests.hmi.support import SimProcess

pytestmark = pytest.mark.timeout(120)
SIM_LAUNCHER = ("tests.hmi.protected_sim",)
REST_HEADERS = PLC


def test_login_first_then_live_data_and_blob_export(
    hmi: Callable[..., Hmi], sim: SimProcess, rest: httpx.Client, tmp_path: Path
) -> None:
    anonymous = httpx.get(sim.url + "/api/v1/status", timeout=10)
    assert anonymous.status_code == 401  # the cell really protects its reads
    h = hmi()
    page = h.page
    page.goto("/#/history")
    expect(page.locator("#tb-stream")).to_have_text("log in to see live data")
    expect(page.locator("main")).to_contain_text("Reads are protected")
    page.click("main a[href='#/login']")
    page.fill("#login-token", "sim-operator-token")
    page.press("#login-token", "Enter")
    expect(page.locator("#tb-role")).to_have_text("sim-operator (operator)")
    expect(page.locator("#tb-stream")).to_have_attribute("data-stream", "live", timeout=15000)
    expect(page.locator("#tb-state-value")).to_have_text(rest.get("/status").json()["state"])

    record = run_cycle(rest, "PROT-1")
    expect(page.locator('[data-testid="verdict"]')).to_contain_text("part PROT-1")

    h.go("history")
    expect(page.locator("#history-table tbody tr").first).to_have_attribute(
        "data-cycle", record["cycle_id"]
    )
    export = page.locator("#history-export button")
    expect(export).to_have_text("Export CSV (these filters)")
    with page.expect_download() as info:
        export.click()
    saved = tmp_path / "export.csv"
    info.value.save_as(saved)
    text = saved.read_text("utf-8")
    expected = rest.get("/results.csv").text
    assert text == expected and record["cycle_id"] in text
    assert page.evaluate("sessionStorage.getItem('cellctl.token')") == "sim-operator-token"
