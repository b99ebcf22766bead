"""A locked SQLite database: a real second connection holds the write lock. Bounded retries,
then PersistenceError (never a silent drop); a lock released in time is waited out."""

from __future__ import annotations

import sqlite3
import threading
import time
from pathlib import Path

import pytest

from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.errors import PersistenceError
from cellctl.persistence.store import ResultStore
from tests.persistence.conftest import PROVENANCE


def _store(tmp_path: Path) -> tuple[ResultStore, Path]:
    path = tmp_path / "locked.db"
    engine = make_engine(f"sqlite:///{path}", busy_timeout_ms=50)
    upgrade(engine)
    return ResultStore(engine, attempts=3, retry_delay_s=0.02), path


def _lock(path: Path) -> sqlite3.Connection:
    other = sqlite3.connect(path, isolation_level=None, timeout=0, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")  # the write lock, held until COMMIT/ROLLBACK
    other.execute(
        "INSERT INTO audit_log (at, actor_role, actor_name, action, detail) "
        "VALUES ('2026-01-01 00:00:00', 'engineer', 'other', 'lock', '{}')"
    )
    return other


def test_write_lock_held_gives_persistence_error_after_bounded_retries(tmp_path: Path) -> None:
    store, path = _store(tmp_path)
    running = store.create_cycle(part_id="A", idempotency_key=None, provenance=PROVENANCE)
    other = _lock(path)
    try:
        t0 = time.perf_counter()
        with pytest.raises(PersistenceError, match="after 3 attempts"):
            store.create_cycle(part_id="B", idempotency_key=None, provenance=PROVENANCE)
        with pytest.raises(PersistenceError, match="locked"):
            store.finish_cycle(
                running.cycle_id,
                state="aborted",
                decision=None,
                fault_code=0,
                fault_text="x",
                result=None,
                raw_measurements=None,
                timings=None,
            )
        elapsed = time.perf_counter() - t0
        # 2 calls x (3 x 50 ms busy wait + 20 + 40 ms back-off): bounded, not hanging.
        assert elapsed < 2.0
        # WAL: readers are not blocked by the writer.
        got = store.get(running.cycle_id)
        assert got is not None and got.state == "running"
    finally:
        other.rollback()
        other.close()
    # Nothing was half-written; the store works again once the lock is gone.
    assert [r.part_id for r in store.list_results()] == ["A"]
    store.finish_cycle(
        running.cycle_id,
        state="aborted",
        decision=None,
        fault_code=0,
        fault_text="x",
        result=None,
        raw_measurements=None,
        timings=None,
    )


def test_a_short_lock_is_waited_out_by_the_retries(tmp_path: Path) -> None:
    store, path = _store(tmp_path)
    other = _lock(path)

    def release() -> None:
        time.sleep(0.12)
        other.commit()

    t = threading.Thread(target=release)
    t.start()
    try:
        rec = store.create_cycle(part_id="B", idempotency_key=None, provenance=PROVENANCE)
    finally:
        t.join()
        other.close()
    assert store.get(rec.cycle_id) == rec
    assert store.list_audit()[0]["action"] == "lock"  # the other writer's commit is kept
