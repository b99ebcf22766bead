"""The database itself refuses rows that break the invariants (CHECK / UNIQUE), on both
backends: raw inserts that bypass ResultStore's own checks."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import pytest
import sqlalchemy as sa

from cellctl.persistence.tables import cycles

NOW = datetime(2026, 12, 1, 6, 0, tzinfo=UTC)


def row(**changes: Any) -> dict[str, Any]:
    base: dict[str, Any] = {
        "cycle_id": "c1",
        "part_id": "A",
        "idempotency_key": None,
        "state": "done",
        "decision": "accept",
        "fault_code": 0,
        "fault_text": "",
        "started_at": NOW,
        "finished_at": NOW,
        "program_name": "p",
        "program_version": "1",
        "program_sha256": "0" * 64,
        "software_version": "0.1.0",
        "provenance": {},
    }
    base.update(changes)
    return base


def insert(engine: sa.Engine, values: dict[str, Any]) -> None:
    with engine.begin() as conn:
        conn.execute(sa.insert(cycles).values(**values))


def test_a_valid_row_is_accepted(engine: sa.Engine) -> None:
    insert(engine, row())
    insert(engine, row(cycle_id="c2", state="fault", decision=None, fault_code=3))
    insert(engine, row(cycle_id="c3", state="running", decision=None, finished_at=None))
    with engine.connect() as conn:
        assert conn.execute(sa.select(sa.func.count()).select_from(cycles)).scalar_one() == 3


@pytest.mark.parametrize(
    ("changes", "constraint"),
    [
        ({"state": "fault", "decision": "reject", "fault_code": 2}, "decision_only_when_done"),
        ({"state": "aborted", "decision": "accept"}, "decision_only_when_done"),
        (
            {"state": "running", "decision": "reject", "finished_at": None},
            "decision_only_when_done",
        ),
        # accept + fault also breaks done_without_fault: PostgreSQL may name either.
        ({"decision": "accept", "fault_code": 4}, "no_accept_with_fault|done_without_fault"),
        ({"decision": None}, "done_has_decision"),
        ({"decision": "reject", "fault_code": 4}, "done_without_fault"),
        ({"state": "fault", "decision": None, "fault_code": 0}, "fault_has_code"),
        ({"state": "exploded", "decision": None}, "state_known"),
        ({"decision": "maybe"}, "decision_known"),
        ({"state": "running", "decision": None}, "finished_iff_not_running"),
        ({"finished_at": None}, "finished_iff_not_running"),
        ({"state": "aborted", "decision": None, "fault_code": -1}, "fault_code_nonnegative"),
    ],
)
def test_violating_insert_fails_at_the_database(
    engine: sa.Engine, changes: dict[str, Any], constraint: str
) -> None:
    with pytest.raises(sa.exc.IntegrityError) as info:
        insert(engine, row(**changes))
    if engine.dialect.name == "postgresql":  # SQLite names only the first failing check
        assert any(name in str(info.value) for name in constraint.split("|"))
    with engine.connect() as conn:
        assert conn.execute(sa.select(sa.func.count()).select_from(cycles)).scalar_one() == 0


def test_idempotency_keys_are_unique_at_the_database(engine: sa.Engine) -> None:
    insert(engine, row(idempotency_key="k"))
    with pytest.raises(sa.exc.IntegrityError):
        insert(engine, row(cycle_id="c2", idempotency_key="k"))
    insert(engine, row(cycle_id="c3", idempotency_key=None))
    insert(engine, row(cycle_id="c4", idempotency_key=None))  # many rows without a key
