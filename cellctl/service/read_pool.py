"""Result reads for the REST API in a worker process.

Measured with ``cellctl bench load`` (docs/benchmarks.md): a page of results costs the
interpreter several milliseconds of SQLAlchemy row handling, record conversion and JSON
encoding. In a worker THREAD that time still holds the interpreter lock, and the PLC's
``/api/v1/status`` polls queued behind it missed the 5 ms p99 (6-9 ms with two clients
querying results ten times a second). A worker PROCESS with its own database connection does
the whole read and hands back finished JSON bytes, so the event loop only copies them.

SQLite in WAL mode and PostgreSQL both let a second process read while the service writes;
the worker never writes. ``workers = 0`` keeps the reads in a thread (the tests' in-process
services, and machines where a process is too dear).
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing
import os
from collections.abc import Callable
from concurrent.futures import Executor, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import structlog

from cellctl.persistence.db import make_engine
from cellctl.persistence.store import ResultStore
from cellctl.service.orphans import exit_with_service

log = structlog.get_logger("cellctl.service")

_STORE: ResultStore | None = None  # the worker process's own store (one per process)


def _init_worker(db_url: str, service_pid: int) -> None:
    global _STORE
    exit_with_service(service_pid)
    _STORE = ResultStore(make_engine(db_url))


def _render(value: Any) -> bytes:
    # Starlette's JSONResponse encoding: strict JSON (no NaN), compact, UTF-8.
    return json.dumps(value, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode()


def _summary(record: Any, drops: frozenset[str]) -> dict[str, Any]:
    item = {k: v for k, v in record.to_json().items() if k not in drops}
    item["failed"] = [str(f.get("id")) for f in record.features if f.get("status") != "ok"]
    return item


SUMMARY_DROPS = frozenset({"features", "provenance", "timings"})


def page_json(store: ResultStore, filters: dict[str, Any], summary: bool) -> bytes:
    """``GET /api/v1/results`` as JSON bytes: ``{"results", "count", "total"}``."""
    records, total = store.page_results(**filters)
    items = [_summary(r, SUMMARY_DROPS) if summary else r.to_json() for r in records]
    return _render({"results": items, "count": len(items), "total": total})


def cycle_json(store: ResultStore, cycle_id: str) -> bytes | None:
    """``GET /api/v1/cycles/{id}`` as JSON bytes; None for an unknown id."""
    record = store.get(cycle_id)
    return None if record is None else _render(record.to_json())


def _in_worker(fn: Callable[..., bytes | None], *args: Any) -> bytes | None:
    assert _STORE is not None, "read worker not initialised"
    return fn(_STORE, *args)


class ReadPool:
    """Runs :func:`page_json` / :func:`cycle_json` in a worker process (``workers`` >= 1) or
    in a thread on the service's own store (``workers`` = 0). A worker that died is replaced
    and the read is answered from a thread meanwhile: a read never fails for the pool's sake.
    """

    def __init__(self, store: ResultStore, db_url: str, workers: int):
        self.store = store
        self.db_url = db_url
        self.workers = workers
        self._pool: Executor | None = self._new_pool()

    def _new_pool(self) -> Executor | None:
        if self.workers == 0:
            return None
        return ProcessPoolExecutor(
            self.workers,
            mp_context=multiprocessing.get_context("forkserver"),
            initializer=_init_worker,
            initargs=(self.db_url, os.getpid()),
        )

    async def warm_up(self) -> None:
        """Start the worker and open its connection now, not at the first read."""
        if self._pool is not None:
            await self.run(cycle_json, "warm-up")

    async def run(self, fn: Callable[..., bytes | None], *args: Any) -> bytes | None:
        if self._pool is None:
            return await asyncio.to_thread(fn, self.store, *args)
        loop = asyncio.get_running_loop()
        try:
            return await loop.run_in_executor(self._pool, _in_worker, fn, *args)
        except BrokenProcessPool:
            log.warning("read worker died; replacing it")
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new_pool()
            return await asyncio.to_thread(fn, self.store, *args)

    def close(self) -> None:
        """Stop the worker and wait for it: its database connection must be gone before the
        service closes its own, so that SQLite's last close checkpoints the WAL into the
        database file (a worker still holding a connection would leave the data in -wal)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


__all__ = ["ReadPool", "cycle_json", "page_json"]
