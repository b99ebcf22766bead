"""Calibration: the active calibration, golden-sample cycles, activation; the audit log.

``POST /calibration/golden-cycles`` queues a golden-sample cycle on the controller's one
sequencer task (like a part cycle; 409 when not ready or busy). In simulation the golden sample
is put on the fixture first and a part (same seed) back afterwards; the reference coordinates
may then be omitted (the virtual world's golden sample stands in for the CMM report). The cycle
only *proposes* a calibration: ``POST .../{id}/activate`` activates it (engineer's explicit
confirmation), records an audit entry and changes the provenance of every later cycle.

Golden runs are kept in memory (the newest :data:`KEEP_RUNS`); the drift is measured against the
last golden run of this service process that completed its measurement. Units: mm, and the
gantry parameters' own units (mm, cosines, scale factors).
"""

from __future__ import annotations

import asyncio
import dataclasses
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Annotated, Any

import structlog
from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field

from cellctl.calibration.calfile import Calibration, document_checksum
from cellctl.persistence.store import ResultStore, iso_utc, make_provenance, utc_now
from cellctl.sequencer.faults import FaultCode, fault_from_exception
from cellctl.sequencer.golden import (
    DEFAULT_DRIFT_LIMIT_MM,
    GoldenOutcome,
    run_golden_cycle,
)
from cellctl.service.auth import Engineer, Principal, Role, require_role
from cellctl.service.controller import CellController, NotReady
from cellctl.service.routers.deps import Controller, Hub, Store

log = structlog.get_logger("cellctl.service")

router = APIRouter(tags=["calibration"])

KEEP_RUNS = 50
GOLDEN_LABEL = "golden"

#: Engineer role; admits anyone when the settings open reads.
EngineerReader = Annotated[Principal, Depends(require_role(Role.engineer, read=True))]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Vector3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
RunId = Annotated[str, Path(max_length=64)]


@dataclass
class GoldenRun:
    """One golden-sample cycle as the service tracks it."""

    golden_cycle_id: str
    requested_by: Principal
    drift_limit_mm: float
    state: str = "queued"  # queued | running | done | fault
    started_at: str | None = None
    finished_at: str | None = None
    fault_code: int = 0
    fault_text: str = ""
    outcome: GoldenOutcome | None = None
    activated_at: str | None = None
    activated_by: Principal | None = None

    def superseded(self, active: Calibration | None) -> bool:
        """True when the active calibration is no longer the one this proposal was fitted
        from (another calibration was activated since): activating it would discard that."""
        o = self.outcome
        return (
            self.activated_at is None
            and o is not None
            and o.proposed is not None
            and active is not o.active
        )

    def to_json(self, active: Calibration | None) -> dict[str, Any]:
        o = self.outcome
        return {
            "golden_cycle_id": self.golden_cycle_id,
            "state": self.state,
            "requested_by": _who(self.requested_by),
            "started_at": self.started_at,
            "finished_at": self.finished_at,
            "fault_code": self.fault_code,
            "fault_text": self.fault_text,
            "active": None if o is None or o.active is None else _identity(o.active),
            "proposed": None if o is None or o.proposed is None else _identity(o.proposed),
            "calibration_error": None if o is None else o.calibration_error,
            "parameters": [] if o is None else [p.to_json() for p in o.parameters],
            "rms_before_mm": None if o is None else o.rms_before_mm,
            "rms_after_mm": None if o is None else o.rms_after_mm,
            "deviations_mm": None if o is None else o.deviations_mm,
            "drift_mm": None if o is None else o.drift_mm,
            "drift_max_mm": None if o is None else o.drift_max_mm,
            "drift_limit_mm": self.drift_limit_mm,
            "drift_alarm": False if o is None else o.drift_alarm,
            "activated": self.activated_at is not None,
            "activated_at": self.activated_at,
            "activated_by": None if self.activated_by is None else _who(self.activated_by),
            "superseded": self.superseded(active),
        }


@dataclass
class GoldenRuns:
    """The golden runs of this service process (newest :data:`KEEP_RUNS`) and the evaluated
    deviations of the last one that measured, for the next run's drift (mm)."""

    runs: OrderedDict[str, GoldenRun] = field(default_factory=OrderedDict)
    last_deviations_mm: dict[str, list[float]] | None = None

    def add(self, run: GoldenRun) -> None:
        self.runs[run.golden_cycle_id] = run
        while len(self.runs) > KEEP_RUNS:
            self.runs.popitem(last=False)


def _who(p: Principal) -> dict[str, str]:
    return {"role": p.role.name if p.role is not None else "anonymous", "name": p.name}


def checksum_of(cal: Calibration) -> str:
    """The calibration's sha256 (computed from its document when it carries none)."""
    return cal.checksum or document_checksum(cal.to_document())


def _identity(cal: Calibration) -> dict[str, Any]:
    return {"name": cal.name, "created_at": cal.created_at, "checksum": checksum_of(cal)}


def _runs(request: Request) -> GoldenRuns:
    state = request.app.state
    runs: GoldenRuns | None = getattr(state, "golden_runs", None)
    if runs is None:
        runs = state.golden_runs = GoldenRuns()
    return runs


Runs = Annotated[GoldenRuns, Depends(_runs)]


async def _audit(store: ResultStore, who: Principal, action: str, detail: dict[str, Any]) -> None:
    await asyncio.to_thread(
        store.audit,
        actor_role=_who(who)["role"],
        actor_name=who.name,
        action=action,
        detail=detail,
    )


def _not_found(run_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, detail=f"unknown golden cycle {run_id!r}")


def _conflict(reason: str) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, detail=reason)


# ---------------------------------------------------------------------- the active calibration


@router.get("/calibration", responses={404: {"description": "no active calibration"}})
async def get_calibration(_: EngineerReader, controller: Controller) -> dict[str, Any]:
    """The active calibration: name, created_at, checksum (sha256), method, sensor_noise_mm,
    parameters ``[{"name", "value", "standard_uncertainty"}]`` (parameter units; uncertainty
    null where unknown or fixed), fixed, unidentifiable, source."""
    cal: Calibration | None = controller.sequencer.calibration
    if cal is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            detail="no active calibration: the cell evaluates without gantry compensation",
        )
    doc = cal.to_document()
    values = doc["gantry"]["parameters"]
    uncertainty = doc["gantry"]["standard_uncertainty"]
    return {
        **_identity(cal),
        "method": cal.method,
        "sensor_noise_mm": float(cal.sensor_noise_mm),
        "parameters": [
            {"name": n, "value": values[n], "standard_uncertainty": uncertainty.get(n)}
            for n in values
        ],
        "fixed": list(cal.fixed),
        "unidentifiable": list(cal.unidentifiable),
        "source": doc["source"],
    }


# ---------------------------------------------------------------------- golden-sample cycles


class GoldenCycleRequest(BaseModel):
    """``reference_mm``: the golden sample's reference (CMM) coordinates, part frame, mm, one
    ``[x, y, z]`` per point the part program measures; may be omitted in simulation only.
    ``drift_limit_mm``: drift alarm limit per axis (default 0.1 mm)."""

    model_config = ConfigDict(extra="forbid")
    reference_mm: dict[str, Vector3] | None = Field(default=None, max_length=64)
    drift_limit_mm: float = Field(default=DEFAULT_DRIFT_LIMIT_MM, gt=0, le=10)


class GoldenCycleAccepted(BaseModel):
    golden_cycle_id: str


def _reference(body: GoldenCycleRequest, controller: CellController, sim: Any) -> dict[str, Any]:
    ids: list[str] = list(controller.sequencer.program.measurement_ids)
    if body.reference_mm is None:
        if sim is None:
            raise HTTPException(
                status.HTTP_422_UNPROCESSABLE_CONTENT,
                detail="reference_mm is required: the golden sample's reference coordinates "
                "(part frame, mm) for " + ", ".join(ids),
            )
        world_ref = sim.world.golden.reference_mm()
        return {k: [float(v) for v in world_ref[k]] for k in ids}
    missing = [k for k in ids if k not in body.reference_mm]
    unknown = sorted(set(body.reference_mm) - set(ids))
    if missing or unknown:
        parts = []
        if missing:
            parts.append("lacks " + ", ".join(missing))
        if unknown:
            parts.append("has unknown point(s) " + ", ".join(unknown))
        raise HTTPException(
            status.HTTP_422_UNPROCESSABLE_CONTENT,
            detail=f"reference_mm {' and '.join(parts)} (the program measures {', '.join(ids)})",
        )
    return {k: body.reference_mm[k] for k in ids}


def _golden_job(
    run: GoldenRun,
    runs: GoldenRuns,
    controller: CellController,
    sim: Any,
    reference: dict[str, Any],
) -> Any:
    hub = controller.hub

    async def job(cancelled: bool) -> None:
        run.started_at = iso_utc(utc_now())
        if cancelled:
            _finish_fault(run, int(FaultCode.CANCELLED), FaultCode.CANCELLED.text)
            return
        run.state = "running"
        before = None
        if sim is not None:
            before = await asyncio.to_thread(sim.truth)
            await asyncio.to_thread(sim.load_golden)
        try:
            outcome = await run_golden_cycle(
                controller.sequencer,
                run.golden_cycle_id,
                reference_mm=reference,
                previous_deviations_mm=runs.last_deviations_mm,
                drift_limit_mm=run.drift_limit_mm,
            )
        except Exception as exc:  # not ready after all, or a bad reference
            code, text = fault_from_exception(exc)
            _finish_fault(run, int(code), text)
            log.warning("golden cycle refused", golden_cycle_id=run.golden_cycle_id, error=text)
            return
        finally:
            if sim is not None:
                # The part back: the same seed when it had one (explicit deviations are not
                # kept by the simulator: then a fresh part).
                seed = None if before is None else before.seed
                await asyncio.to_thread(sim.load_part, seed)
        run.outcome = outcome
        run.finished_at = iso_utc(utc_now())
        if outcome.cycle.state == "done":
            run.state = "done"
            if outcome.deviations_mm is not None:
                runs.last_deviations_mm = outcome.deviations_mm
        else:
            run.state = "fault"
            run.fault_code = int(outcome.cycle.fault_code)
            run.fault_text = str(outcome.cycle.fault_text or "")
        summary = {
            "golden_cycle_id": run.golden_cycle_id,
            "state": run.state,
            "fault_code": run.fault_code,
            "proposed": outcome.proposed is not None,
            "rms_before_mm": outcome.rms_before_mm,
            "rms_after_mm": outcome.rms_after_mm,
            "drift_max_mm": outcome.drift_max_mm,
            "drift_limit_mm": outcome.drift_limit_mm,
            "drift_alarm": outcome.drift_alarm,
        }
        hub.publish("golden", summary)
        if outcome.drift_alarm:
            log.warning(
                "golden sample drift alarm",
                golden_cycle_id=run.golden_cycle_id,
                drift_max_mm=outcome.drift_max_mm,
                drift_limit_mm=outcome.drift_limit_mm,
            )
            hub.publish(
                "alarm",
                {
                    "alarm": "golden_drift",
                    "golden_cycle_id": run.golden_cycle_id,
                    "text": f"golden sample drift {outcome.drift_max_mm:.3f} mm exceeds "
                    f"{outcome.drift_limit_mm:.3f} mm",
                    "drift_max_mm": outcome.drift_max_mm,
                    "drift_limit_mm": outcome.drift_limit_mm,
                },
            )

    return job


def _finish_fault(run: GoldenRun, code: int, text: str) -> None:
    run.state = "fault"
    run.fault_code = code
    run.fault_text = text
    run.finished_at = iso_utc(utc_now())


@router.post(
    "/calibration/golden-cycles",
    status_code=status.HTTP_202_ACCEPTED,
    responses={
        409: {"description": "not ready or busy (detail gives the reason)"},
        422: {"description": "bad or missing reference coordinates"},
    },
)
async def start_golden_cycle(
    request: Request,
    who: Engineer,
    controller: Controller,
    store: Store,
    runs: Runs,
    body: GoldenCycleRequest | None = None,
) -> GoldenCycleAccepted:
    """Queue a golden-sample cycle (role engineer). It measures the golden sample, proposes a
    calibration and measures the drift; it activates nothing. 409 when not ready or busy."""
    body = body or GoldenCycleRequest()
    sim = request.app.state.hardware.sim
    reference = _reference(body, controller, sim)
    run = GoldenRun("", who, body.drift_limit_mm)
    job = _golden_job(run, runs, controller, sim, reference)
    try:
        run.golden_cycle_id = await controller.submit_job(GOLDEN_LABEL, job)
    except NotReady as exc:
        raise _conflict(exc.reason) from None
    runs.add(run)
    await _audit(store, who, "calibration.golden_cycle", {"golden_cycle_id": run.golden_cycle_id})
    return GoldenCycleAccepted(golden_cycle_id=run.golden_cycle_id)


@router.get(
    "/calibration/golden-cycles/{golden_cycle_id}",
    responses={404: {"description": "unknown golden cycle"}},
)
async def get_golden_cycle(
    golden_cycle_id: RunId, _: EngineerReader, controller: Controller, runs: Runs
) -> dict[str, Any]:
    """The golden cycle: state (queued, running, done, fault), the active and proposed
    calibrations' identity, ``parameters`` side by side (``active``, ``active_u``,
    ``proposed``, ``proposed_u``), rms_before_mm / rms_after_mm of the fit, deviations_mm,
    drift_mm, drift_max_mm, drift_limit_mm, drift_alarm, activated, superseded."""
    run = runs.runs.get(golden_cycle_id)
    if run is None:
        raise _not_found(golden_cycle_id)
    return run.to_json(controller.sequencer.calibration)


@router.post(
    "/calibration/golden-cycles/{golden_cycle_id}/activate",
    responses={
        404: {"description": "unknown golden cycle"},
        409: {"description": "not finished, no proposal, already activated, superseded, busy"},
    },
)
async def activate_golden_cycle(
    golden_cycle_id: RunId,
    who: Engineer,
    controller: Controller,
    store: Store,
    hub: Hub,
    runs: Runs,
) -> dict[str, Any]:
    """Activate the golden cycle's proposed calibration (role engineer): every later cycle is
    evaluated with it and records it in its provenance. Writes an audit entry."""
    run = runs.runs.get(golden_cycle_id)
    if run is None:
        raise _not_found(golden_cycle_id)
    active: Calibration | None = controller.sequencer.calibration
    o = run.outcome
    if run.activated_at is not None:
        raise _conflict(f"golden cycle {golden_cycle_id} was already activated")
    if run.state != "done" or o is None:
        raise _conflict(f"golden cycle {golden_cycle_id} is {run.state}: nothing to activate")
    if o.proposed is None:
        raise _conflict(
            f"golden cycle {golden_cycle_id} proposed no calibration: {o.calibration_error}"
        )
    if run.superseded(active):
        raise _conflict(
            f"golden cycle {golden_cycle_id} is superseded: another calibration was activated "
            "since it ran; run a new golden cycle"
        )
    proposed = dataclasses.replace(o.proposed, checksum=checksum_of(o.proposed))
    program = controller.sequencer.program
    try:
        await controller.activate_calibration(proposed, make_provenance(program, proposed))
    except NotReady as exc:
        raise _conflict(exc.reason) from None
    run.activated_at = iso_utc(utc_now())
    run.activated_by = who
    detail = {
        "golden_cycle_id": golden_cycle_id,
        "calibration": _identity(proposed),
        "previous": None if active is None else _identity(active),
    }
    await _audit(store, who, "calibration.activate", detail)
    hub.publish("calibration", {"active": _identity(proposed), "golden_cycle_id": golden_cycle_id})
    return {"golden_cycle_id": golden_cycle_id, "activated": True, "active": _identity(proposed)}


# ---------------------------------------------------------------------- audit log


@router.get("/audit", tags=["audit"])
async def list_audit(
    _: Engineer,
    store: Store,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    """``{"entries": [{"id", "at", "actor_role", "actor_name", "action", "detail"}], "count"}``,
    newest first (role engineer, whatever the open-reads setting: it says who did what)."""
    entries = await asyncio.to_thread(store.list_audit, limit)
    return {"entries": entries, "count": len(entries)}
