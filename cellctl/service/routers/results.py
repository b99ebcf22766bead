"""Results: ``GET /results`` (newest first, every state) and ``GET /results/{id}.csv``."""

from __future__ import annotations

import asyncio
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, Query, status
from fastapi.responses import PlainTextResponse

from cellctl.persistence.store import cycle_csv
from cellctl.service.auth import Reader
from cellctl.service.routers.deps import Store

router = APIRouter(tags=["results"])


@router.get("/results")
async def list_results(
    _: Reader,
    store: Store,
    part_id: Annotated[str | None, Query(max_length=64)] = None,
    since: Annotated[
        datetime | None, Query(description="ISO 8601; without a zone it is taken as UTC")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    """``{"results": [cycle objects as GET /cycles/{id}], "count": n}``, newest first, every
    cycle accepted by ``POST /cycles`` (done, fault, aborted, running)."""
    if since is not None and since.tzinfo is None:
        since = since.replace(tzinfo=UTC)
    records = await asyncio.to_thread(store.list_results, part_id=part_id, since=since, limit=limit)
    items = [r.to_json() for r in records]
    return {"results": items, "count": len(items)}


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
