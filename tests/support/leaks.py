"""A test fails on leaked asyncio tasks (as ophyd-async's do): a driver or a sequencer that
leaves a reader, poller or reconnect task behind after ``close()`` is a bug. Conftests import
:func:`no_leaked_tasks` to make it autouse for their directory."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest


@pytest.fixture(autouse=True)
async def no_leaked_tasks() -> AsyncIterator[None]:
    before = asyncio.all_tasks()
    yield
    me = asyncio.current_task()
    leaked: set[asyncio.Task[object]] = set()
    for _ in range(50):  # up to 0.5 s for tasks that are finishing their cancellation
        leaked = {t for t in asyncio.all_tasks() - before if t is not me and not t.done()}
        if not leaked:
            return
        await asyncio.sleep(0.01)
    names = ", ".join(sorted(f"{t.get_name()}:{t.get_coro()!r}" for t in leaked))
    pytest.fail(f"test leaked {len(leaked)} asyncio task(s): {names}")
