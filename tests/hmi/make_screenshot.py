"""The README's screenshot of the HMI's main page (1280x800): ``python -m tests.hmi.make_screenshot
[docs/img/hmi-main.png]``. Starts ``cellctl sim`` on a temporary SQLite file, runs a few cycles
through REST (the last one a part with P3 off by 1.2 mm, so the picture shows a reject) and
photographs the cell page logged in as the PLC role."""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import httpx

from tests.hmi.support import CHROMIUM_ARGS, TOKENS, SimProcess, find_chromium

PLC = {"Authorization": f"Bearer {TOKENS['plc']}"}
DEFAULT_OUT = Path(__file__).resolve().parents[2] / "docs" / "img" / "hmi-main.png"


def _cycle(c: httpx.Client, part_id: str) -> None:
    while not c.get("/status").json()["ready"]:
        time.sleep(0.05)
    cycle_id = c.post("/cycles", json={"part_id": part_id}, headers=PLC).json()["cycle_id"]
    while c.get("/status").json()["last_cycle_id"] != cycle_id:
        time.sleep(0.05)


def main(out: Path) -> None:
    chromium = find_chromium()
    if chromium is None:
        raise SystemExit("no Chromium: set $CELLCTL_CHROMIUM")
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as tmp:
        sim = SimProcess(Path(tmp) / "cell.sqlite", seed=5, time_scale=50)
        try:
            with httpx.Client(base_url=sim.url + "/api/v1", timeout=15) as c:
                for i in range(3):
                    c.post("/sim/part", json={"seed": 10 + i}, headers=PLC)
                    _cycle(c, f"A1-{i + 1:04d}")
                c.post("/sim/part", json={"deviations": {"P3": [1.2, 0.0, 0.0]}}, headers=PLC)
                _cycle(c, "A1-0004")
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
                context = browser.new_context(
                    base_url=sim.url, viewport={"width": 1280, "height": 800}
                )
                context.add_init_script(
                    f"sessionStorage.setItem('cellctl.token', '{TOKENS['plc']}')"
                )
                page = context.new_page()
                page.goto("/#/live")
                page.wait_for_selector('#tb-stream[data-stream="live"]')
                page.wait_for_selector('[data-testid="verdict"][data-verdict="reject"]')
                page.wait_for_timeout(1200)  # heartbeat shown, fonts settled
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out))
                browser.close()
        finally:
            sim.stop()
    print(out)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_OUT)
