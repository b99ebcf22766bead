"""Dependencies shared by the routers (Annotated aliases)."""

from __future__ import annotations

import math
import re
from datetime import datetime
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BeforeValidator

from cellctl.persistence.store import ResultStore
from cellctl.service.alarms import AlarmBook
from cellctl.service.controller import CellController
from cellctl.service.events import EventHub
from cellctl.service.read_pool import ReadPool


# The accessors are ``async def``: FastAPI runs a plain ``def`` dependency in its thread pool,
# a thread hop per request that the PLC's /status poll does not need.
async def _controller(request: Request) -> CellController:
    controller: CellController = request.app.state.controller
    return controller


async def _store(request: Request) -> ResultStore:
    store: ResultStore = request.app.state.store
    return store


async def _reads(request: Request) -> ReadPool:
    reads: ReadPool = request.app.state.reads
    return reads


async def _hub(request: Request) -> EventHub:
    hub: EventHub = request.app.state.hub
    return hub


async def _alarms(request: Request) -> AlarmBook:
    alarms: AlarmBook = request.app.state.alarms
    return alarms


Controller = Annotated[CellController, Depends(_controller)]
Store = Annotated[ResultStore, Depends(_store)]
Hub = Annotated[EventHub, Depends(_hub)]
Reads = Annotated[ReadPool, Depends(_reads)]
Alarms = Annotated[AlarmBook, Depends(_alarms)]

_ISO_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}")


def _iso_8601(value: Any) -> Any:
    # pydantic also takes a number as Unix seconds; the contract says ISO 8601 only.
    if isinstance(value, str) and _ISO_DATE.match(value):
        return value
    if isinstance(value, datetime):
        return value
    raise ValueError(f"expected an ISO 8601 date-time (e.g. 2026-01-31T08:00:00Z), got {value!r}")


#: A date-time parameter given in ISO 8601 only (never Unix seconds).
IsoDateTime = Annotated[datetime, BeforeValidator(_iso_8601)]


def _finite(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)  # "nan", "inf": JSON has no such numbers
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


async def validation_error_answer(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's 422 for a request that fails validation (same ``{"detail": [errors]}``), but
    with non-finite numbers of the echoed input as strings: a body such as ``{"part_id": NaN}``
    (Python's json reads it) made the default answer fail to encode, a 500."""
    assert isinstance(exc, RequestValidationError)
    detail = _finite(jsonable_encoder(exc.errors()))
    return JSONResponse({"detail": detail}, status_code=422)
