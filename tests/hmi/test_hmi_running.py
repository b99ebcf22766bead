"""A running cycle in the HMI, on a slower simulated cell (time scale 8: a cycle takes seconds):
step and progress shown live, Cancel offered to the operator and not to the PLC role, and the
operator's Cancel cancels the cycle (fault 14 from REST), cleared with Reset."""

from __future__ import annotations

import re
from collections.abc import Callable

import httpx
import pytest
from playwright.sync_api import expect

from cellctl.sequencer.faults import FaultCode
from tests.hmi.conftest import PLC, Hmi, wait_status

pytestmark = pytest.mark.timeout(120)
SIM_TIME_SCALE = 8


def _trigger(rest: httpx.Client, part_id: str) -> str:
    wait_status(rest, lambda s: s["ready"])
    r = rest.post("/cycles", json={"part_id": part_id}, headers=PLC)
    assert r.status_code == 202, r.text
    cycle_id: str = r.json()["cycle_id"]
    return cycle_id


def test_plc_sees_progress_but_no_cancel(hmi: Callable[..., Hmi], rest: httpx.Client) -> None:
    h = hmi(role="plc")
    page = h.open()
    cycle_id = _trigger(rest, "RUN-PLC")
    expect(page.locator("#cell-state")).to_have_text("running")
    expect(page.locator("#cell-part")).to_have_text("RUN-PLC")
    expect(page.locator("#cell-step")).to_have_text(re.compile(r"^\S+ \(\d+/\d+\)$"), timeout=10000)
    assert page.eval_on_selector("#cell-progress", "p => p.value > 0 && p.value <= p.max")
    expect(page.locator("#cancel-button")).to_be_hidden()
    expect(page.locator("#cancel-note")).to_have_text("Cancel needs role operator (you are plc)")
    h.shot("live-running")
    status = wait_status(rest, lambda s: s["last_cycle_id"] == cycle_id, 60)
    assert status["fault_code"] == 0, f"the cycle faulted: {status}"
    expect(page.locator('[data-testid="verdict"]')).to_contain_text("part RUN-PLC", timeout=10000)


def test_operator_cancels_a_running_cycle(hmi: Callable[..., Hmi], rest: httpx.Client) -> None:
    h = hmi(role="operator")
    page = h.open()
    cycle_id = _trigger(rest, "RUN-OP")
    cancel = page.locator("#cancel-button")
    expect(cancel).to_be_visible()
    cancel.click()
    wait_status(rest, lambda s: s["last_cycle_id"] == cycle_id and s["cycle_id"] is None, 60)
    record = rest.get(f"/cycles/{cycle_id}").json()
    assert record["fault_code"] == FaultCode.CANCELLED, record
    verdict = page.locator('[data-testid="verdict"]')
    expect(verdict).to_contain_text("part RUN-OP")
    expect(verdict).to_contain_text(record["fault_text"])
    expect(page.locator("#fault-box")).to_be_visible()
    page.click("#reset-button")
    expect(page.locator("#cell-state")).to_have_text("ready", timeout=30000)
    expect(page.locator("#fault-box")).to_be_hidden()
