"""Alarms: ``GET /alarms`` and ``POST /alarms/{alarm_id}/acknowledge`` (operator, audited).

The book is in memory (:mod:`cellctl.service.alarms`); the acknowledgement is also an audit
entry ``alarm.acknowledge`` (detail: ``alarm_id``, ``kind``, ``text``)."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Path, status

from cellctl.service.auth import Operator, Reader
from cellctl.service.routers.deps import Alarms, Store

router = APIRouter(tags=["alarms"])

AlarmId = Annotated[str, Path(max_length=64)]


@router.get("/alarms")
async def list_alarms(_: Reader, alarms: Alarms) -> dict[str, Any]:
    """``{"alarms": [alarm, ...]}``: active and recently acknowledged, newest first."""
    return {"alarms": alarms.list_alarms()}


@router.post("/alarms/{alarm_id}/acknowledge", responses={404: {"description": "unknown alarm"}})
async def acknowledge_alarm(
    alarm_id: AlarmId, who: Operator, alarms: Alarms, store: Store
) -> dict[str, Any]:
    """Acknowledge the alarm (again: unchanged, no new audit entry); 200 the alarm."""
    before = alarms.get(alarm_id)
    if before is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown alarm {alarm_id!r}")
    assert who.role is not None  # Operator admits tokens only
    if before["acknowledged"]:
        return before
    # Audited first: an acknowledgement that is not on record does not happen.
    await asyncio.to_thread(
        store.audit,
        actor_role=who.role.name,
        actor_name=who.name,
        action="alarm.acknowledge",
        detail={"alarm_id": alarm_id, "kind": before["kind"], "text": before["text"]},
    )
    try:
        return alarms.acknowledge(alarm_id, actor_role=who.role.name, actor_name=who.name)
    except KeyError:  # dropped from the book meanwhile (trimmed)
        raise HTTPException(
            status.HTTP_404_NOT_FOUND, detail=f"unknown alarm {alarm_id!r}"
        ) from None
