"""Fixtures of the browser tests: ``cellctl sim`` per module, one headless Chromium per session,
and :class:`Hmi` pages that record every console error/warning, page error and request URL
(a test fails on any console problem, and on a token in any URL)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.hmi.support import CHROMIUM_ARGS, TOKENS, SimProcess, find_chromium

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts" / "hmi"
PLC = {"Authorization": f"Bearer {TOKENS['plc']}"}


@pytest.fixture(scope="session")
def chromium_path() -> str:
    path = find_chromium()
    if path is None:
        reason = "no Chromium: set $CELLCTL_CHROMIUM or install Debian's chromium"
        if os.environ.get("CI"):
            pytest.fail(reason)
        pytest.skip(reason)
    return path


@pytest.fixture(scope="module")
def browser(chromium_path: str) -> Iterator[Any]:
    # Module scope, not session: Playwright's sync API runs an event loop in the main thread
    # while it is open, and every pytest-asyncio test after it would fail with "Runner.run()
    # cannot be called from a running event loop". Closed at the end of each HMI module.
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def _time_scale(module: Any) -> float:
    return float(getattr(module, "SIM_TIME_SCALE", 50))


@pytest.fixture(scope="module")
def sim(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[SimProcess]:
    """``cellctl sim`` for one test module, on its own SQLite file; the module's
    SIM_TIME_SCALE (default 50) sets the speed, its SIM_LAUNCHER (default ``cellctl sim``) the
    program. One at a time: a second simulated cell
    calibrating at start would starve the first one's watchdog heartbeats on 2 cores."""
    db = tmp_path_factory.mktemp("hmi") / "cell.sqlite"
    launcher = tuple(getattr(request.module, "SIM_LAUNCHER", ("cellctl", "sim")))
    p = SimProcess(db, seed=5, time_scale=_time_scale(request.module), launcher=launcher)
    try:
        yield p
    finally:
        p.stop()


@pytest.fixture(scope="module")
def rest(request: pytest.FixtureRequest, sim: SimProcess) -> Iterator[httpx.Client]:
    """REST on the module's cell; the module's REST_HEADERS (default none: open reads) go
    with every request."""
    headers = dict(getattr(request.module, "REST_HEADERS", {}))
    with httpx.Client(base_url=sim.url + "/api/v1", timeout=15, headers=headers) as c:
        wait_status(c, lambda s: s["ready"], 30)
        yield c


@pytest.fixture(autouse=True)
def ready_cell(rest: httpx.Client) -> None:
    """Each test starts on a ready cell: a fault left by an earlier test (or by the simulated
    watchdogs on an overloaded machine) is cleared and reset here, so it cannot cascade."""
    status = wait_status(rest, lambda s: s["ready"] or s["state"] in ("fault", "estop"), 30)
    if not status["ready"]:
        rest.delete("/sim/faults", headers=PLC)
        assert rest.post("/reset", headers=PLC).status_code == 202
        wait_status(rest, lambda s: s["ready"], 30)


def wait_status(
    c: httpx.Client, predicate: Callable[[dict[str, Any]], bool], timeout_s: float = 20
) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while True:
        status: dict[str, Any] = c.get("/status").json()
        if predicate(status):
            return status
        if time.monotonic() > end:
            raise AssertionError(f"status never matched: {status}")
        time.sleep(0.02)


def run_cycle(c: httpx.Client, part_id: str) -> dict[str, Any]:
    """Trigger over REST as the PLC would, wait until it is the last cycle: its record."""
    wait_status(c, lambda s: s["ready"])
    r = c.post("/cycles", json={"part_id": part_id}, headers=PLC)
    assert r.status_code == 202, r.text
    cycle_id = r.json()["cycle_id"]
    wait_status(c, lambda s: s["last_cycle_id"] == cycle_id and s["cycle_id"] is None)
    record: dict[str, Any] = c.get(f"/cycles/{cycle_id}").json()
    return record


class Hmi:
    """One browser context and page on the HMI. ``role``: the token put in sessionStorage
    before the page loads (as the login form does); None: not logged in."""

    def __init__(
        self,
        browser: Any,
        base_url: str,
        *,
        role: str | None = None,
        viewport: tuple[int, int] = (1280, 800),
    ):
        self.context = browser.new_context(
            base_url=base_url, viewport={"width": viewport[0], "height": viewport[1]}
        )
        if role is not None:
            self.context.add_init_script(
                f"sessionStorage.setItem('cellctl.token', {json.dumps(TOKENS[role])})"
            )
        self.page = self.context.new_page()
        self.problems: list[str] = []
        self.urls: list[str] = []
        self.page.on("console", self._console)
        self.page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        self.page.on("request", lambda r: self.urls.append(r.url))

    def _console(self, msg: Any) -> None:
        if msg.type in ("error", "warning"):
            self.problems.append(f"console {msg.type}: {msg.text} at {msg.location}")

    def open(self, route: str = "live") -> Any:
        """Load the HMI at ``#/route`` and wait until the events stream is live."""
        self.page.goto(f"/#/{route}")
        self.page.wait_for_selector('#tb-stream[data-stream="live"]', timeout=15000)
        self.page.evaluate("window.__noReload = 'same page'")
        return self.page

    def go(self, route: str) -> None:
        """Navigate inside the page (hash change, no reload)."""
        self.page.evaluate("r => { location.hash = r; }", f"#/{route}")

    def not_reloaded(self) -> bool:
        return bool(self.page.evaluate("window.__noReload === 'same page'"))

    def shot(self, name: str) -> None:
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(ARTIFACTS / f"{name}.png"), full_page=True)

    def check(self) -> None:
        """No console error/warning, no page error, no token in a URL, no cookie."""
        assert not self.problems, "\n".join(self.problems)
        leaked = [u for u in self.urls if any(t in u for t in TOKENS.values())]
        assert not leaked, f"token in request URLs: {leaked}"
        assert self.context.cookies() == [], "the HMI set a cookie"
        assert self.urls, "no request recorded"


@pytest.fixture
def hmi(browser: Any, sim: SimProcess) -> Iterator[Callable[..., Hmi]]:
    """Factory of Hmi pages; every page is checked (console, URLs) when the test ends."""
    made: list[Hmi] = []

    def make(**kwargs: Any) -> Hmi:
        h = Hmi(browser, sim.url, **kwargs)
        made.append(h)
        return h

    yield make
    try:
        for h in made:
            h.check()
    finally:
        for h in made:
            h.context.close()
