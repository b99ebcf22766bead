"""ResultStore.list_results / page_results / count_results: paging (offset), the until,
decision and state filters and the total, on SQLite and PostgreSQL. Expectations come from a
plain Python model of the rows the test created (filter, sort newest first, slice)."""

from __future__ import annotations

import itertools
from datetime import datetime, timedelta
from typing import Any

import numpy as np
import pytest

from cellctl.persistence.errors import PersistenceError
from cellctl.persistence.store import CycleRecord, ResultStore
from tests.persistence.conftest import PROVENANCE

N_CYCLES = 30


def _finish(store: ResultStore, cycle_id: str, kind: str) -> CycleRecord:
    if kind in ("accept", "reject"):
        return store.finish_cycle(
            cycle_id, state="done", decision=kind, fault_code=0, fault_text="",
            result={"decision": kind, "features": [{"id": "P1", "status": "ok"}]},
            raw_measurements=None, timings=None,
        )  # fmt: skip
    return store.finish_cycle(
        cycle_id, state="fault" if kind == "fault" else "aborted", decision=None,
        fault_code=3 if kind == "fault" else 0,
        fault_text=kind, result=None, raw_measurements=None, timings=None,
    )  # fmt: skip


@pytest.fixture
def history(store: ResultStore) -> list[CycleRecord]:
    """N_CYCLES cycles of parts A/B/C in random final states (some left running)."""
    rng = np.random.default_rng(11)
    kinds = ("accept", "reject", "fault", "aborted", "running")
    made = []
    for _ in range(N_CYCLES):
        part = str(rng.choice(["A", "B", "C"]))
        rec = store.create_cycle(part_id=part, idempotency_key=None, provenance=PROVENANCE)
        kind = str(rng.choice(kinds, p=[0.4, 0.25, 0.15, 0.1, 0.1]))
        made.append(rec if kind == "running" else _finish(store, rec.cycle_id, kind))
    return made


def _model(made: list[CycleRecord], **f: Any) -> list[str]:
    rows = [
        r
        for r in made
        if (f.get("part_id") is None or r.part_id == f["part_id"])
        and (f.get("since") is None or r.started_at >= f["since"])
        and (f.get("until") is None or r.started_at < f["until"])
        and (f.get("decision") is None or r.decision == f["decision"])
        and (f.get("state") is None or r.state == f["state"])
    ]
    rows.sort(key=lambda r: (r.started_at, r.cycle_id), reverse=True)
    return [r.cycle_id for r in rows]


def test_filters_pages_and_totals_agree_with_the_model(
    store: ResultStore, history: list[CycleRecord]
) -> None:
    mid = history[N_CYCLES // 2].started_at
    filter_sets: list[dict[str, Any]] = [
        {},
        {"part_id": "A"},
        {"decision": "accept"},
        {"decision": "reject", "part_id": "B"},
        {"state": "fault"},
        {"state": "running"},
        {"state": "done", "since": mid},
        {"until": mid},
        {"since": history[3].started_at, "until": history[20].started_at, "state": "done"},
    ]
    assert {r.state for r in history} >= {"done", "fault", "running"}
    for f in filter_sets:
        expected = _model(history, **f)
        assert store.count_results(**f) == len(expected), f
        assert [r.cycle_id for r in store.list_results(**f, limit=1000)] == expected, f
        for limit, offset in itertools.product((1, 4, 7), (0, 3, len(expected))):
            page, total = store.page_results(**f, limit=limit, offset=offset)
            assert total == len(expected), f
            assert [r.cycle_id for r in page] == expected[offset : offset + limit], (f, offset)
        # pages of 4 concatenate to the whole list, without overlap or gap
        pages = [
            [r.cycle_id for r in store.list_results(**f, limit=4, offset=o)]
            for o in range(0, len(expected) + 4, 4)
        ]
        assert list(itertools.chain(*pages)) == expected, f


def test_until_is_exclusive_and_defaults_are_unchanged(
    store: ResultStore, history: list[CycleRecord]
) -> None:
    t = history[10].started_at
    before = [r.cycle_id for r in store.list_results(until=t, limit=1000)]
    assert history[10].cycle_id not in before and history[9].cycle_id in before
    assert history[10].cycle_id in [r.cycle_id for r in store.list_results(since=t, limit=1000)]
    # the old call: newest first, every state, 100 at most
    assert [r.cycle_id for r in store.list_results()] == _model(history)[:100]
    page, total = store.page_results(with_total=False)
    assert total is None and [r.cycle_id for r in page] == _model(history)


def test_bad_filter_values_are_refused_by_name(store: ResultStore) -> None:
    with pytest.raises(PersistenceError, match="offset"):
        store.list_results(offset=-1)
    with pytest.raises(PersistenceError, match="limit"):
        store.page_results(limit=0)
    with pytest.raises(PersistenceError, match="decision"):
        store.list_results(decision="maybe")
    with pytest.raises(PersistenceError, match="state"):
        store.count_results(state="finished")
    with pytest.raises(PersistenceError, match="until"):
        store.list_results(until=datetime(2026, 1, 1))
    with pytest.raises(PersistenceError, match="since"):
        store.count_results(since=datetime(2026, 1, 1) - timedelta(days=1))
