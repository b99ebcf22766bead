"""Driver tests fail on leaked asyncio tasks (tests/support/leaks.py)."""

from __future__ import annotations

from tests.support.leaks import no_leaked_tasks

__all__ = ["no_leaked_tasks"]
