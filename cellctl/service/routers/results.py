"""Results: ``GET /results`` (newest first, every state; filters, paging, summaries),
``GET /results.csv`` (the filtered history as CSV) and ``GET /results/{id}.csv``."""

from __future__ import annotations

import asyncio
import csv
import io
import math
from collections.abc import AsyncIterator, Iterable
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Path, Query, Response, status
from fastapi.responses import PlainTextResponse, StreamingResponse

from cellctl.persistence.errors import PersistenceError
from cellctl.persistence.store import CycleRecord, ResultStore, cycle_csv, iso_utc, utc_now
from cellctl.service.auth import Reader
from cellctl.service.read_pool import page_json
from cellctl.service.routers.deps import IsoDateTime, Reads, Store
from cellctl.service.routers.render import JSON_OBJECT_200

router = APIRouter(tags=["results"])

#: Columns of ``GET /results.csv``: one row per cycle and feature (a cycle without features is
#: one row with the feature columns empty). Lengths in mm, times ISO 8601 UTC.
HISTORY_COLUMNS: tuple[str, ...] = (
    "cycle_id",
    "part_id",
    "started_at",
    "finished_at",
    "state",
    "decision",
    "fault_code",
    "feature",
    *(f"{what}_{axis}_mm" for what in ("nominal", "measured", "deviation") for axis in "xyz"),
    "tolerance_x_mm",
    "tolerance_y_mm",
    "tolerance_z_mm",
    "status",
)
#: Cycles read from the database per chunk of the CSV export (bounded memory).
EXPORT_CHUNK = 200
#: Keys a summary result leaves out (it gains ``failed`` instead).

PartId = Annotated[str | None, Query(max_length=64)]
Since = Annotated[
    IsoDateTime | None, Query(description="ISO 8601, inclusive; without a zone it is taken as UTC")
]
Until = Annotated[
    IsoDateTime | None,
    Query(description="ISO 8601, exclusive (started before it); without a zone UTC"),
]
Decision = Annotated[Literal["accept", "reject"] | None, Query()]
State = Annotated[Literal["done", "fault", "aborted", "running"] | None, Query()]


def _utc(value: datetime | None) -> datetime | None:
    """``value`` as an aware UTC datetime (naive: taken as UTC); 422 when it has no UTC
    equivalent (e.g. year 1 with a positive offset)."""
    if value is None:
        return None
    if value.tzinfo is None:
        value = value.replace(tzinfo=UTC)
    try:
        return value.astimezone(UTC)
    except OverflowError:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=f"time {value.isoformat()} is out of range",
        ) from None


@router.get(
    "/results",
    response_model=None,
    responses={**JSON_OBJECT_200, 422: {"description": "bad filter or paging value"}},
)
async def list_results(
    _: Reader,
    reads: Reads,
    part_id: PartId = None,
    since: Since = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
    until: Until = None,
    decision: Decision = None,
    state: State = None,
    summary: bool = False,
) -> Response:
    """``{"results": [cycle objects as GET /cycles/{id}], "count": n, "total": N}``, newest
    first, every cycle accepted by ``POST /cycles`` (done, fault, aborted, running). ``total``:
    the cycles matching the filters, ignoring limit and offset. ``summary``: each result
    without features, provenance and timings, with ``failed`` (feature ids not ``ok``)."""

    filters = {
        "part_id": part_id,
        "since": _utc(since),
        "until": _utc(until),
        "decision": decision,
        "state": state,
        "limit": limit,
        "offset": offset,
    }
    try:
        body = await reads.run(page_json, filters, summary)
    except PersistenceError as exc:  # a filter the query types let through
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, detail=str(exc)) from None
    assert body is not None
    return Response(body, media_type="application/json")


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ""
    return str(value)


def _vector(feature: dict[str, Any], key: str) -> list[str]:
    values = feature.get(key)
    if not isinstance(values, list) or len(values) != 3:
        return ["", "", ""]
    return [_cell(v) for v in values]


def history_rows(records: Iterable[CycleRecord]) -> Iterable[list[str]]:
    """The :data:`HISTORY_COLUMNS` rows of ``records``."""
    for record in records:
        head = [
            record.cycle_id,
            record.part_id,
            iso_utc(record.started_at) or "",
            iso_utc(record.finished_at) or "",
            record.state,
            record.decision or "",
            str(record.fault_code),
        ]
        if not record.features:
            yield head + [""] * (len(HISTORY_COLUMNS) - len(head))
            continue
        for f in record.features:
            row = [*head, str(f.get("id", ""))]
            for key in ("nominal_mm", "measured_mm", "deviation_mm", "tolerance_mm"):
                row += _vector(f, key)
            row.append(str(f.get("status", "")))
            yield row


def _csv_text(rows: Iterable[list[str]]) -> str:
    out = io.StringIO()
    csv.writer(out, lineterminator="\n").writerows(rows)
    return out.getvalue()


async def _history(store: ResultStore, filters: dict[str, Any]) -> AsyncIterator[str]:
    yield _csv_text([list(HISTORY_COLUMNS)])
    offset = 0
    while True:
        records = await asyncio.to_thread(
            store.list_results, **filters, limit=EXPORT_CHUNK, offset=offset
        )
        if records:
            yield _csv_text(history_rows(records))
        if len(records) < EXPORT_CHUNK:
            return
        offset += len(records)


@router.get(
    "/results.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}, 422: {"description": "bad filter value"}},
)
async def results_csv(
    _: Reader,
    store: Store,
    part_id: PartId = None,
    since: Since = None,
    until: Until = None,
    decision: Decision = None,
    state: State = None,
) -> StreamingResponse:
    """The filtered history, newest first: one row per cycle and feature (:data:`HISTORY_COLUMNS`:
    cycle, times, state, decision, fault code, feature id, nominal/measured/deviation and
    tolerance per axis in mm, status); a cycle without features is one row. Cycles started
    after the request are not included (the export is a consistent snapshot in time)."""
    now = utc_now()
    end = _utc(until)
    filters: dict[str, Any] = {
        "part_id": part_id,
        "since": _utc(since),
        "until": now if end is None or end > now else end,
        "decision": decision,
        "state": state,
    }
    stamp = now.strftime("%Y%m%dT%H%M%SZ")
    return StreamingResponse(
        _history(store, filters),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="cellctl-results-{stamp}.csv"'},
    )


@router.get(
    "/results/{cycle_id}.csv",
    response_class=PlainTextResponse,
    responses={404: {"description": "unknown cycle"}},
)
async def result_csv(
    cycle_id: Annotated[str, Path(max_length=64)], _: Reader, store: Store
) -> PlainTextResponse:
    """One cycle as CSV: one row per feature (nominal, measured, deviation per axis, mm)."""
    record = await asyncio.to_thread(store.get, cycle_id)
    if record is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown cycle {cycle_id!r}")
    return PlainTextResponse(
        cycle_csv(record),
        media_type="text/csv; charset=utf-8",
        headers={"Content-Disposition": f'attachment; filename="{cycle_id}.csv"'},
    )
