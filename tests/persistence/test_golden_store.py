"""GoldenStore on SQLite and PostgreSQL: the life of a golden run, the drift baseline, the
activation rules (in the store and as CHECK constraints), aborting at start-up, retries on a
locked database."""

from __future__ import annotations

import math
import sqlite3
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.engine import Engine

from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.errors import CycleNotFoundError, CycleStateError, PersistenceError
from cellctl.persistence.golden_store import GoldenMeasurement, GoldenStore
from cellctl.persistence.tables import golden_runs

IDS = ("P1", "P2", "P3", "P4", "P5", "P6")
PARAMETER = {"name": "h_x", "active": 1.0, "active_u": 0.1, "proposed": 1.1, "proposed_u": None}


@pytest.fixture
def golden(engine: Engine) -> GoldenStore:
    return GoldenStore(engine)


def measurement(rng: np.random.Generator, *, proposal: bool = True) -> GoldenMeasurement:
    """A measurement with random deviations (mm) and a proposal document standing in for a
    calibration file's (the store keeps documents as they are)."""
    deviations = {k: rng.normal(0, 0.05, 3).tolist() for k in IDS}
    doc = {"name": "golden-x", "gantry": {"l0_mm": 1650.0}, "checksum": {"value": "ab" * 32}}
    return GoldenMeasurement(
        raw_measurements={k: rng.uniform(0, 1000, 3).tolist() for k in IDS},
        active={"name": "cal-a", "created_at": "2026-01-01T00:00:00Z", "checksum": "cd" * 32},
        proposed={"name": "golden-x", "created_at": "2026-12-13T00:00:00Z", "checksum": "ab" * 32}
        if proposal
        else None,
        proposed_document=doc if proposal else None,
        calibration_error=None if proposal else "singular fit",
        parameters=[PARAMETER],
        rms_before_mm=float(rng.uniform(0.1, 0.4)),
        rms_after_mm=float(rng.uniform(0.001, 0.02)),
        deviations_mm=deviations,
        drift_mm=None,
        drift_max_mm=None,
        drift_alarm=False,
    )


def new_run(golden: GoldenStore, run_id: str, **kw: Any) -> None:
    golden.create_run(
        run_id, requested_by_role="engineer", requested_by_name="e1", drift_limit_mm=0.1, **kw
    )


def test_life_of_a_run_round_trips(golden: GoldenStore) -> None:
    rng = np.random.default_rng(1)
    reference = {k: rng.uniform(0, 500, 3).tolist() for k in IDS}
    new_run(golden, "g1", reference_mm=reference)
    queued = golden.get("g1")
    assert queued is not None and queued.state == "queued"
    assert queued.started_at is None and queued.finished_at is None
    assert queued.requested_at.tzinfo is not None and queued.reference_mm == reference
    started = golden.start_run("g1")
    assert started.state == "running" and started.started_at is not None
    m = measurement(rng)
    done = golden.finish_run("g1", state="done", measurement=m)
    assert done.state == "done" and done.fault_code == 0
    assert done.finished_at is not None and done.started_at == started.started_at
    assert done.started_at <= done.finished_at
    for name in (
        "raw_measurements", "active", "proposed", "proposed_document", "calibration_error",
        "parameters", "rms_before_mm", "rms_after_mm", "deviations_mm", "drift_alarm",
    ):  # fmt: skip
        assert getattr(done, name) == getattr(m, name), name
    assert golden.get("g1") == done
    body = done.to_json(active_checksum="cd" * 32)
    assert body["requested_by"] == {"role": "engineer", "name": "e1"}
    assert body["started_at"].endswith("Z") and body["superseded"] is False
    assert done.to_json(active_checksum="ef" * 32)["superseded"] is True  # another is active
    assert set(done.summary_json()) <= set(body)


def test_transitions_are_refused_where_they_make_no_sense(golden: GoldenStore) -> None:
    with pytest.raises(CycleNotFoundError):
        golden.start_run("nope")
    with pytest.raises(CycleNotFoundError):
        golden.finish_run("nope", state="fault", fault_code=14, fault_text="x")
    new_run(golden, "g1")
    with pytest.raises(PersistenceError):  # the same id twice
        new_run(golden, "g1")
    with pytest.raises(CycleStateError, match="fault code"):
        golden.finish_run("g1", state="done", fault_code=3)
    with pytest.raises(CycleStateError, match="fault code"):
        golden.finish_run("g1", state="fault", fault_code=0)
    with pytest.raises(CycleStateError):
        golden.finish_run("g1", state="aborted", fault_code=0)  # type: ignore[arg-type]
    # cancelled before it started: from queued straight to fault, started = finished
    ended = golden.finish_run("g1", state="fault", fault_code=14, fault_text="cancelled")
    assert ended.started_at == ended.finished_at
    with pytest.raises(CycleStateError, match="already fault"):
        golden.finish_run("g1", state="fault", fault_code=14, fault_text="again")
    with pytest.raises(CycleStateError, match="not queued"):
        golden.start_run("g1")
    with pytest.raises(CycleStateError):
        new_run(golden, "g2", state="done")
    bad = measurement(np.random.default_rng(2))
    bad = GoldenMeasurement(**{**bad.__dict__, "rms_after_mm": math.nan})
    new_run(golden, "g3", state="running")
    with pytest.raises(PersistenceError):  # NaN is not stored
        golden.finish_run("g3", state="done", measurement=bad)
    golden_nan_deviation = GoldenMeasurement(deviations_mm={"P1": [math.inf, 0.0, 0.0]})
    with pytest.raises(PersistenceError, match="deviations_mm"):
        golden.finish_run("g3", state="done", measurement=golden_nan_deviation)
    still = golden.get("g3")
    assert still is not None and still.state == "running"  # nothing half-written


def test_drift_baseline_is_the_newest_run_that_measured(golden: GoldenStore) -> None:
    rng = np.random.default_rng(3)
    assert golden.drift_baseline() is None
    new_run(golden, "a", state="running")
    first = measurement(rng)
    golden.finish_run("a", state="done", measurement=first)
    new_run(golden, "b", state="running")
    second = measurement(rng, proposal=False)  # measured, fit failed: still a baseline
    golden.finish_run("b", state="done", measurement=second)
    new_run(golden, "c", state="running")
    golden.finish_run("c", state="fault", fault_code=5, fault_text="door open")  # no measure
    new_run(golden, "d", state="running")  # still running: not a baseline
    base = golden.drift_baseline()
    assert base is not None and base.golden_cycle_id == "b"
    assert base.deviations_mm == second.deviations_mm
    assert [r.golden_cycle_id for r in golden.list_runs()] == ["d", "c", "b", "a"]
    assert [r.golden_cycle_id for r in golden.list_runs(2)] == ["d", "c"]
    for bad in (0, 1001, True):
        with pytest.raises(PersistenceError, match="limit"):
            golden.list_runs(bad)


def test_abort_open_ends_queued_and_running_runs(golden: GoldenStore) -> None:
    new_run(golden, "q")
    new_run(golden, "r", state="running")
    new_run(golden, "f", state="running")
    golden.finish_run("f", state="fault", fault_code=6, fault_text="heartbeat")
    assert golden.abort_open("service restarted") == ["q", "r"]
    for run_id in ("q", "r"):
        record = golden.get(run_id)
        assert record is not None and record.state == "aborted"
        assert record.fault_text == "service restarted" and record.finished_at is not None
        assert record.started_at is not None
    f = golden.get("f")
    assert f is not None and f.state == "fault" and f.fault_text == "heartbeat"
    assert golden.abort_open("again") == []


def test_activation_once_only_for_a_done_proposal(golden: GoldenStore, engine: Engine) -> None:
    rng = np.random.default_rng(4)
    assert golden.newest_activation() is None
    new_run(golden, "nofit", state="running")
    golden.finish_run("nofit", state="done", measurement=measurement(rng, proposal=False))
    with pytest.raises(CycleStateError, match="no proposal"):
        golden.activate("nofit", actor_role="engineer", actor_name="e1", base_checksum=None)
    new_run(golden, "broken", state="running")
    golden.finish_run("broken", state="fault", fault_code=3, fault_text="axis")
    with pytest.raises(CycleStateError, match="fault"):
        golden.activate("broken", actor_role="engineer", actor_name="e1", base_checksum=None)
    with pytest.raises(CycleNotFoundError):
        golden.activate("nope", actor_role="engineer", actor_name="e1", base_checksum=None)
    for run_id in ("one", "two"):
        new_run(golden, run_id, state="running")
        golden.finish_run(run_id, state="done", measurement=measurement(rng))
    one = golden.activate("one", actor_role="engineer", actor_name="e1", base_checksum="00" * 32)
    assert one.activated and one.activated_by_name == "e1" and one.base_checksum == "00" * 32
    assert one.superseded("whatever") is False  # activated: never superseded
    with pytest.raises(CycleStateError, match="already activated"):
        golden.activate("one", actor_role="engineer", actor_name="e2", base_checksum=None)
    time.sleep(0.002)  # distinct activation times (microsecond resolution)
    golden.activate("two", actor_role="engineer", actor_name="e2", base_checksum=None)
    newest = golden.newest_activation()
    assert newest is not None and newest.golden_cycle_id == "two" and newest.base_checksum is None
    # The database itself refuses an activation of a run that is not done with a proposal.
    with pytest.raises(sa.exc.IntegrityError), engine.begin() as conn:
        conn.execute(
            sa.update(golden_runs)
            .where(golden_runs.c.golden_cycle_id == "broken")
            .values(activated_at=one.activated_at, activated_by_role="x", activated_by_name="y")
        )
    with pytest.raises(sa.exc.IntegrityError), engine.begin() as conn:
        conn.execute(
            sa.update(golden_runs)
            .where(golden_runs.c.golden_cycle_id == "broken")
            .values(state="done")  # a done run with a fault code
        )


def test_a_locked_database_is_retried_then_refused(tmp_path: Path) -> None:
    path = tmp_path / "locked.db"
    engine = make_engine(f"sqlite:///{path}", busy_timeout_ms=50)
    upgrade(engine)
    golden = GoldenStore(engine, attempts=3, retry_delay_s=0.02)
    new_run(golden, "g1", state="running")
    other = sqlite3.connect(path, isolation_level=None, timeout=0, check_same_thread=False)
    other.execute("BEGIN IMMEDIATE")  # the write lock, held until ROLLBACK
    try:
        with pytest.raises(PersistenceError, match="after 3 attempts"):
            golden.finish_run("g1", state="fault", fault_code=5, fault_text="door")
        record = golden.get("g1")  # WAL: reads go on
        assert record is not None and record.state == "running"
    finally:
        other.rollback()
        other.close()
    assert golden.finish_run("g1", state="fault", fault_code=5, fault_text="door").state == "fault"
    engine.dispose()
