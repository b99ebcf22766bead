"""``GET /config`` and ``PATCH /config`` (role engineer): the runtime-changeable settings.

What may change and why only that: :mod:`cellctl.service.runtime_config`. A PATCH names only
the fields it changes; an unknown field (``tokens``, ``host`` ...) or a bad value is a 422
naming it. Each changed field is one audit entry ``config.change`` with detail ``{"field",
"old", "new"}`` (the entry carries the role, the token's name and the time). 409 while a cycle
or a golden run is under way (queued or running): no cycle is evaluated under settings other
than those in force when it was accepted. If the audit entry cannot be written, the change is
undone and the answer is 503: a change that is not on record does not stay.
"""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field
from pydantic.json_schema import SkipJsonSchema

from cellctl.persistence.errors import PersistenceError
from cellctl.service.auth import Engineer, ErrorOut, Principal
from cellctl.service.routers.deps import Controller, Store
from cellctl.service.runtime_config import MAX_DRIFT_LIMIT_MM, RuntimeConfig, UncertainPolicy

router = APIRouter(tags=["config"])


async def _runtime(request: Request) -> RuntimeConfig:
    state = request.app.state
    runtime: RuntimeConfig | None = getattr(state, "runtime_config", None)
    if runtime is None:
        runtime = state.runtime_config = RuntimeConfig.from_settings(state.settings)
    return runtime


Runtime = Annotated[RuntimeConfig, Depends(_runtime)]


class ConfigOut(BaseModel):
    """The runtime settings. ``uncertain_policy`` null: the part program's default
    (``program_uncertain_policy``). ``golden_drift_limit_mm``: mm."""

    uncertain_policy: UncertainPolicy | None
    program_uncertain_policy: str
    golden_drift_limit_mm: float


def _no_default(schema: dict[str, Any]) -> None:
    schema.pop("default", None)


class ConfigPatch(BaseModel):
    """The fields to change (absent: unchanged). ``uncertain_policy`` null: back to the
    program's default. ``golden_drift_limit_mm``: mm, > 0 and <= 10."""

    model_config = ConfigDict(extra="forbid")
    uncertain_policy: UncertainPolicy | None = None
    # Optional but not nullable: SkipJsonSchema keeps null out of the document (the route
    # refuses an explicit null with a 422).
    golden_drift_limit_mm: (
        Annotated[float, Field(gt=0, le=MAX_DRIFT_LIMIT_MM, allow_inf_nan=False)]
        | SkipJsonSchema[None]
    ) = Field(default=None, json_schema_extra=_no_default)


class ConfigChange(BaseModel):
    field: str
    old: Any
    new: Any


class ConfigChanged(ConfigOut):
    changes: list[ConfigChange]


def _out(runtime: RuntimeConfig, controller: Any) -> dict[str, Any]:
    return {
        **runtime.to_json(),
        "program_uncertain_policy": str(controller.sequencer.program.defaults.uncertain_policy),
    }


@router.get("/config")
async def get_config(_: Engineer, runtime: Runtime, controller: Controller) -> ConfigOut:
    """The runtime-changeable settings (role engineer, whatever the open-reads setting)."""
    return ConfigOut(**_out(runtime, controller))


@router.patch(
    "/config",
    responses={
        409: {"model": ErrorOut, "description": "a cycle or golden run is under way"},
        503: {"model": ErrorOut, "description": "the audit entry could not be written"},
    },
)
async def patch_config(
    body: ConfigPatch, who: Engineer, runtime: Runtime, controller: Controller, store: Store
) -> ConfigChanged:
    """Change runtime settings (role engineer); each changed field is audited."""
    given = body.model_dump(include=body.model_fields_set)
    if given.get("golden_drift_limit_mm", 0.0) is None:
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail="golden_drift_limit_mm: a number of mm > 0 is required, not null",
        )
    old = runtime.to_json()
    changes = [
        {"field": name, "old": old[name], "new": value}
        for name, value in given.items()
        if old[name] != value
    ]
    if changes:
        busy = controller.status()["cycle_id"]
        if busy is not None:
            raise HTTPException(
                status.HTTP_409_CONFLICT,
                detail=f"busy: cycle {busy} is under way; change the settings between cycles",
            )
        # No await between the check and the change: no cycle starts in between.
        for change in changes:
            setattr(runtime, change["field"], change["new"])
        runtime.apply(controller.sequencer)
        try:
            for change in changes:
                await _audit(store, who, change)
        except PersistenceError as exc:
            for change in changes:
                setattr(runtime, change["field"], change["old"])
            runtime.apply(controller.sequencer)
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE,
                detail=f"configuration not changed: the audit entry could not be written ({exc})",
            ) from None
    return ConfigChanged(**_out(runtime, controller), changes=[ConfigChange(**c) for c in changes])


async def _audit(store: Any, who: Principal, change: dict[str, Any]) -> None:
    await asyncio.to_thread(
        store.audit,
        actor_role=who.role.name if who.role is not None else "anonymous",
        actor_name=who.name,
        action="config.change",
        detail=change,
    )
