"""CSV/JSON export, the per-cycle CSV and ``cellctl results export`` (through its own
argparse builder, as cellctl.cli will register it)."""

from __future__ import annotations

import argparse
import csv
import io
import json
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from cellctl.persistence.cli import add_results_parser
from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.errors import PersistenceError
from cellctl.persistence.store import CSV_COLUMNS, CycleRecord, ResultStore, cycle_csv
from tests.persistence.conftest import PROVENANCE
from tests.persistence.test_store import paper_evaluation


def _fill(store: ResultStore) -> list[CycleRecord]:
    raw, result, _, _ = paper_evaluation()
    doc = result.to_json()
    a = store.create_cycle(part_id="FCM-1", idempotency_key=None, provenance=PROVENANCE)
    a = store.finish_cycle(
        a.cycle_id,
        state="done",
        decision=doc["decision"],
        fault_code=0,
        fault_text="",
        result=doc,
        raw_measurements=raw,
        timings=None,
    )
    b = store.create_cycle(part_id="FCM-2", idempotency_key=None, provenance=PROVENANCE)
    b = store.finish_cycle(
        b.cycle_id,
        state="fault",
        decision=None,
        fault_code=9,
        fault_text="no stripe",
        result=None,
        raw_measurements=None,
        timings=None,
    )
    c = store.create_cycle(part_id="FCM-3", idempotency_key="k", provenance=PROVENANCE)
    return [a, b, c]


def _check_rows(rows: list[dict[str, str]], records: list[CycleRecord]) -> None:
    expected: list[tuple[str, str]] = []
    for r in records:
        expected += [(r.cycle_id, f["id"]) for f in r.features] or [(r.cycle_id, "")]
    assert [(row["cycle_id"], row["feature"]) for row in rows] == expected
    by_id = {r.cycle_id: r for r in records}
    for row in rows:
        rec = by_id[row["cycle_id"]]
        assert row["part_id"] == rec.part_id and row["state"] == rec.state
        assert row["decision"] == (rec.decision or "")
        assert int(row["fault_code"]) == rec.fault_code
        if rec.finished_at is None:
            assert row["finished_at"] == ""
        else:
            assert datetime.fromisoformat(row["finished_at"]) == rec.finished_at
        if row["feature"]:
            f = next(f for f in rec.features if f["id"] == row["feature"])
            for key in ("nominal", "measured", "deviation"):
                got = [float(row[f"{key}_{ax}_mm"]) for ax in "xyz"]
                assert got == f[f"{key}_mm"]
            assert row["status"] == f["status"]


def test_csv_export_one_row_per_cycle_and_feature(store: ResultStore) -> None:
    records = _fill(store)
    text = store.export(None, "csv")
    reader = csv.DictReader(io.StringIO(text))
    assert tuple(reader.fieldnames or ()) == CSV_COLUMNS
    rows = list(reader)
    assert records[0].features and not records[1].features
    _check_rows(rows, records)  # oldest first, faulted and running cycles included
    single = list(csv.DictReader(io.StringIO(cycle_csv(records[0]))))
    _check_rows(single, [records[0]])


def test_json_export_and_since(store: ResultStore) -> None:
    records = _fill(store)
    doc = json.loads(store.export(None, "json"))
    assert doc["count"] == 3
    assert [c["cycle_id"] for c in doc["cycles"]] == [r.cycle_id for r in records]
    first = doc["cycles"][0]
    assert {
        k: v for k, v in first.items() if k not in ("raw_measurements", "idempotency_key")
    } == records[0].to_json()
    assert first["raw_measurements"] == records[0].raw_measurements
    later = json.loads(store.export(records[1].started_at, "json"))
    assert [c["cycle_id"] for c in later["cycles"]] == [records[1].cycle_id, records[2].cycle_id]
    assert json.loads(store.export(datetime.now(UTC) + timedelta(days=1), "json"))["count"] == 0
    with pytest.raises(PersistenceError, match="format"):
        store.export(None, "xml")  # type: ignore[arg-type]


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="cellctl")
    add_results_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_cli_export(db_url: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    records = _fill(ResultStore(engine))
    engine.dispose()
    args = _cli(["results", "export", "--since", "2000-01-01", "--format", "csv", "--db", db_url])
    assert args.handler(args) == 0
    _check_rows(list(csv.DictReader(io.StringIO(capsys.readouterr().out))), records)
    out = tmp_path / "x.json"
    since = records[2].started_at.isoformat()
    args = _cli(
        [
            "results",
            "export",
            "--since",
            since,
            "--format",
            "json",
            "--db",
            db_url,
            "--out",
            str(out),
        ]
    )
    assert args.handler(args) == 0
    doc: dict[str, Any] = json.loads(out.read_text())
    assert [c["cycle_id"] for c in doc["cycles"]] == [records[2].cycle_id]


def test_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        _cli(["results", "export", "--since", "yesterday"])
    assert "ISO 8601" in capsys.readouterr().err
    missing = tmp_path / "none.db"
    args = _cli(["results", "export", "--since", "2026-01-01", "--db", str(missing)])
    with pytest.raises(PersistenceError, match="no SQLite database"):
        args.handler(args)
    assert not missing.exists()
    empty = tmp_path / "empty.db"
    eng = make_engine(str(empty))
    eng.connect().close()  # creates the file, no schema
    eng.dispose()
    args = _cli(["results", "export", "--since", "2026-01-01", "--db", str(empty)])
    with pytest.raises(PersistenceError, match="start the service"):
        args.handler(args)
