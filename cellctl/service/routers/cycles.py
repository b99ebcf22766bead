"""Cycles: trigger (``POST /cycles``), read, cancel; ``POST /reset``."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Header, HTTPException, Path, Response, status
from pydantic import BaseModel, ConfigDict, Field

from cellctl.service.auth import Operator, Plc, Principal, Reader
from cellctl.service.controller import NotReady
from cellctl.service.read_pool import cycle_json
from cellctl.service.routers.deps import Controller, Reads, Store
from cellctl.service.routers.render import JSON_OBJECT_200

router = APIRouter(tags=["cycles"])

ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:\-]{0,63}$"
CycleId = Annotated[str, Path(max_length=64)]
IdempotencyKey = Annotated[
    str | None, Header(alias="Idempotency-Key", min_length=1, max_length=128)
]


class CycleRequest(BaseModel):
    """A cycle trigger: the part's id (letters, digits, ``.``, ``_``, ``:``, ``-``; <= 64)."""

    model_config = ConfigDict(extra="forbid")
    part_id: str = Field(pattern=ID_PATTERN)


class CycleAccepted(BaseModel):
    cycle_id: str


def _conflict(reason: str) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, detail=reason)


async def _audit(store: Any, who: Principal, action: str, detail: dict[str, Any]) -> None:
    await asyncio.to_thread(
        store.audit,
        actor_role=who.role.name if who.role is not None else "anonymous",
        actor_name=who.name,
        action=action,
        detail=detail,
    )


@router.post(
    "/cycles",
    status_code=status.HTTP_202_ACCEPTED,
    responses={409: {"description": "not ready or busy (detail gives the reason)"}},
)
async def trigger_cycle(
    body: CycleRequest,
    who: Plc,
    controller: Controller,
    store: Store,
    idempotency_key: IdempotencyKey = None,
) -> CycleAccepted:
    """Start a cycle for ``part_id`` (role plc or above). A repeated ``Idempotency-Key`` returns
    the same cycle. 409 when the cell is not ready or busy."""
    try:
        cycle_id, created = await controller.submit_cycle(body.part_id, idempotency_key)
    except NotReady as exc:
        raise _conflict(exc.reason) from None
    if created:
        await _audit(store, who, "cycle.trigger", {"cycle_id": cycle_id, "part_id": body.part_id})
    return CycleAccepted(cycle_id=cycle_id)


@router.get(
    "/cycles/{cycle_id}",
    response_model=None,
    responses={**JSON_OBJECT_200, 404: {"description": "unknown cycle"}},
)
async def get_cycle(cycle_id: CycleId, _: Reader, reads: Reads) -> Response:
    """The cycle record: cycle_id, part_id, state, decision, fault_code, fault_text,
    started_at, finished_at, features (as ``cellctl evaluate --json``)."""
    body = await reads.run(cycle_json, cycle_id)
    if body is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown cycle {cycle_id!r}")
    return Response(body, media_type="application/json")


@router.post(
    "/cycles/{cycle_id}/cancel",
    status_code=status.HTTP_202_ACCEPTED,
    responses={404: {"description": "unknown cycle"}, 409: {"description": "not running"}},
)
async def cancel_cycle(
    cycle_id: CycleId, who: Operator, controller: Controller, store: Store
) -> dict[str, Any]:
    """Request cancellation of the running cycle (role operator or above); it ends as
    ``fault`` with the code "cancelled"."""
    if not controller.cancel(cycle_id):
        record = await asyncio.to_thread(store.get, cycle_id)
        if record is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown cycle {cycle_id!r}")
        raise _conflict(f"cycle {cycle_id} is not running (state {record.state})")
    await _audit(store, who, "cycle.cancel", {"cycle_id": cycle_id})
    return {"cycle_id": cycle_id, "cancel_requested": True}


@router.post(
    "/reset",
    status_code=status.HTTP_202_ACCEPTED,
    responses={409: {"description": "a cycle or a reset is under way"}},
)
async def reset(who: Plc, controller: Controller, store: Store) -> dict[str, Any]:
    """Reset the cell after a fault (role plc or above); poll /status until ``ready``."""
    try:
        await controller.request_reset()
    except NotReady as exc:
        raise _conflict(exc.reason) from None
    await _audit(store, who, "cell.reset", {})
    return {"reset": "accepted"}
