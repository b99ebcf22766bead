"""Calibration: the active calibration, golden-sample cycles and their history, activation; the
audit log.

``POST /calibration/golden-cycles`` queues a golden-sample cycle on the controller's one
sequencer task (like a part cycle; 409 when not ready or busy). In simulation the golden sample
is put on the fixture first and a part (same seed) back afterwards; the reference coordinates
may then be omitted (the virtual world's golden sample stands in for the CMM report). The cycle
only *proposes* a calibration: ``POST .../{id}/activate`` activates it (engineer's explicit
confirmation), records an audit entry and changes the provenance of every later cycle.

Golden runs live in the database (:class:`~cellctl.persistence.golden_store.GoldenStore`): each
one is stored (``queued``) before the 202, and updated when it starts and ends. The drift is
measured against the newest stored run that measured the golden sample, whichever service
process ran it. At start (:func:`on_startup`) runs that had not ended become ``aborted`` and the
newest activated proposal becomes the active calibration again, provided the service is
configured with the same calibration as when it was activated (docs/rest-api.md, "Golden
history and restarts"). Units: mm, and the gantry parameters' own units (mm, cosines, scale
factors).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
from dataclasses import dataclass
from typing import Annotated, Any

import structlog
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Query, Request, status
from pydantic import BaseModel, ConfigDict, Field

from cellctl.calibration.calfile import (
    CHECKSUM_ALGORITHM,
    Calibration,
    document_checksum,
    parse_calibration,
)
from cellctl.errors import CalibrationFileError
from cellctl.persistence.errors import CycleStateError, PersistenceError
from cellctl.persistence.golden_store import (
    GoldenEnd,
    GoldenMeasurement,
    GoldenRecord,
    GoldenStore,
)
from cellctl.persistence.store import ResultStore, make_provenance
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

GOLDEN_LABEL = "golden"
#: Default length of the history list (``GET /calibration/golden-cycles``).
DEFAULT_HISTORY = 50
#: The audit log's actor for what the service does at start by itself.
STARTUP_ACTOR = ("service", "startup")
RESTART_TEXT = "service restarted before the golden run ended"

#: Engineer role; admits anyone when the settings open reads.
EngineerReader = Annotated[Principal, Depends(require_role(Role.engineer, read=True))]
Finite = Annotated[float, Field(allow_inf_nan=False)]
Vector3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
RunId = Annotated[str, Path(max_length=64)]


@dataclass
class GoldenRuns:
    """The service's golden-run state in ``app.state.golden_runs``: the store (set by
    :func:`on_startup` in the lifespan) and the checksum of the calibration the service was
    configured with (the base an activation is recorded on; None: none configured)."""

    store: GoldenStore | None = None
    configured_checksum: str | None = None


def _who(p: Principal) -> dict[str, str]:
    return {"role": p.role.name if p.role is not None else "anonymous", "name": p.name}


def checksum_of(cal: Calibration) -> str:
    """The calibration's sha256 (computed from its document when it carries none)."""
    return cal.checksum or document_checksum(cal.to_document())


def _checksum(cal: Calibration | None) -> str | None:
    return None if cal is None else checksum_of(cal)


def _identity(cal: Calibration) -> dict[str, Any]:
    return {"name": cal.name, "created_at": cal.created_at, "checksum": checksum_of(cal)}


def stored_document(cal: Calibration) -> dict[str, Any]:
    """The calibration's document with its checksum, as a calibration file holds it."""
    doc = cal.to_document()
    doc["checksum"] = {"algorithm": CHECKSUM_ALGORITHM, "value": checksum_of(cal)}
    return doc


def calibration_of(record: GoldenRecord) -> Calibration:
    """The run's proposed calibration, read back and verified (checksum) from its stored
    document. CalibrationFileError when it has none or it does not verify."""
    if record.proposed_document is None:
        raise CalibrationFileError(f"golden run {record.golden_cycle_id} proposed no calibration")
    text = json.dumps(record.proposed_document, allow_nan=False)
    return parse_calibration(text, f"golden run {record.golden_cycle_id}")


# async: a plain ``def`` dependency would be run in the thread pool on every request.
async def _runs(request: Request) -> GoldenRuns:
    runs: GoldenRuns = request.app.state.golden_runs
    return runs


async def _golden_store(request: Request) -> GoldenStore:
    runs: GoldenRuns = request.app.state.golden_runs
    store = runs.store
    if store is None:  # the lifespan has not run (or failed)
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, detail="service not started")
    return store


Runs = Annotated[GoldenRuns, Depends(_runs)]
Golden = Annotated[GoldenStore, Depends(_golden_store)]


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


# ---------------------------------------------------------------------- start-up


async def on_startup(
    app: FastAPI, store: ResultStore, configured: Calibration | None
) -> Calibration | None:
    """Called by the lifespan once the database is migrated. Golden runs left ``queued`` or
    ``running`` become ``aborted``; returns the calibration to start with: the newest
    activated golden proposal when it was activated on top of the same configured calibration
    as ``configured`` (same checksum, or both none), else ``configured``. Either way with a
    stored activation, an audit entry says which (``calibration.restore`` or
    ``calibration.restore_skipped``, actor ``service``/``startup``)."""
    golden = GoldenStore(store.engine)
    runs: GoldenRuns = app.state.golden_runs
    runs.store = golden
    runs.configured_checksum = _checksum(configured)
    aborted = await asyncio.to_thread(golden.abort_open, RESTART_TEXT)
    if aborted:
        log.warning("interrupted golden runs aborted", golden_cycle_ids=aborted)
    newest = await asyncio.to_thread(golden.newest_activation)
    if newest is None:
        return configured
    role, name = STARTUP_ACTOR
    detail: dict[str, Any] = {
        "golden_cycle_id": newest.golden_cycle_id,
        "calibration": newest.proposed,
        "configured": None if configured is None else _identity(configured),
    }
    reason: str | None = None
    restored: Calibration | None = None
    if newest.base_checksum != runs.configured_checksum:
        reason = (
            "the configured calibration is not the one this activation was made on: the "
            "configured one is used (activate a golden proposal again to change it)"
        )
    else:
        try:
            restored = calibration_of(newest)
        except CalibrationFileError as exc:
            reason = f"the stored proposal cannot be read back: {exc}"
    if restored is None:
        log.warning("activated calibration not restored", reason=reason, **detail)
        detail["reason"] = reason
        await asyncio.to_thread(
            store.audit,
            actor_role=role,
            actor_name=name,
            action="calibration.restore_skipped",
            detail=detail,
        )
        return configured
    log.info("activated calibration restored", **detail)
    await asyncio.to_thread(
        store.audit, actor_role=role, actor_name=name, action="calibration.restore", detail=detail
    )
    return restored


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


@dataclass
class _Pending:
    """A golden run as its job sees it: the job stores its end only once the request has
    written the run's row (``stored``; ``store_error`` when that failed). ``baseline_mm``:
    the deviations of the newest stored run that measured (the drift reference), or None."""

    drift_limit_mm: float
    baseline_mm: dict[str, Any] | None
    golden_cycle_id: str = ""
    stored: asyncio.Event = dataclasses.field(default_factory=asyncio.Event)
    store_error: str | None = None


def _measurement(outcome: GoldenOutcome) -> GoldenMeasurement:
    raw = outcome.cycle.raw_measurements
    return GoldenMeasurement(
        raw_measurements=None
        if not raw
        else {str(k): [float(c) for c in v] for k, v in dict(raw).items()},
        active=None if outcome.active is None else _identity(outcome.active),
        proposed=None if outcome.proposed is None else _identity(outcome.proposed),
        proposed_document=None if outcome.proposed is None else stored_document(outcome.proposed),
        calibration_error=outcome.calibration_error,
        parameters=[p.to_json() for p in outcome.parameters],
        rms_before_mm=outcome.rms_before_mm,
        rms_after_mm=outcome.rms_after_mm,
        deviations_mm=outcome.deviations_mm,
        drift_mm=outcome.drift_mm,
        drift_max_mm=outcome.drift_max_mm,
        drift_alarm=outcome.drift_alarm,
    )


async def _finish(
    golden: GoldenStore,
    run: _Pending,
    code: int,
    text: str,
    measurement: GoldenMeasurement | None = None,
) -> GoldenRecord | None:
    """Store the run's end, once its row exists; a run that cannot be stored as it ended is
    stored as a PERSISTENCE_FAILED fault if that still works (else it stays open and is
    aborted at the next start). Never raises: the sequencer task must go on."""
    await run.stored.wait()
    run_id = run.golden_cycle_id
    if run.store_error is not None:  # the request was answered 503: there is no row
        log.error("golden run not stored", golden_cycle_id=run_id, error=run.store_error)
        return None
    state: GoldenEnd = "done" if code == 0 else "fault"
    try:
        return await asyncio.to_thread(
            golden.finish_run,
            run_id,
            state=state,
            fault_code=code,
            fault_text=text,
            measurement=measurement,
        )
    except PersistenceError as exc:
        log.error("cannot store the golden run", golden_cycle_id=run_id, error=str(exc))
        error = exc
    try:
        return await asyncio.to_thread(
            golden.finish_run,
            run_id,
            state="fault",
            fault_code=int(FaultCode.PERSISTENCE_FAILED),
            fault_text=f"{FaultCode.PERSISTENCE_FAILED.text}: {error}",
        )
    except PersistenceError:
        return None


def _golden_job(
    run: _Pending,
    app: FastAPI,
    golden: GoldenStore,
    controller: CellController,
    sim: Any,
    reference: dict[str, Any],
) -> Any:
    hub = controller.hub

    async def job(cancelled: bool) -> None:
        # The measurement starts at once (the cell was ready); its row is written by the
        # request meanwhile, and waited for before the end is stored.
        if cancelled:
            await _finish(golden, run, int(FaultCode.CANCELLED), FaultCode.CANCELLED.text)
            return
        before = None
        if sim is not None:
            before = await asyncio.to_thread(sim.truth)
            await asyncio.to_thread(sim.load_golden)
        try:
            outcome = await run_golden_cycle(
                controller.sequencer,
                run.golden_cycle_id,
                reference_mm=reference,
                previous_deviations_mm=run.baseline_mm,
                drift_limit_mm=run.drift_limit_mm,
            )
        except Exception as exc:  # not ready after all, or a bad reference
            refused, why = fault_from_exception(exc)
            await _finish(golden, run, int(refused), why)
            log.warning("golden cycle refused", golden_cycle_id=run.golden_cycle_id, error=why)
            return
        finally:
            if sim is not None:
                # The part back: the same seed when it had one (explicit deviations are not
                # kept by the simulator: then a fresh part).
                seed = None if before is None else before.seed
                await asyncio.to_thread(sim.load_part, seed)
        if outcome.cycle.state == "done":
            code, text = 0, ""
        else:
            code, text = int(outcome.cycle.fault_code), str(outcome.cycle.fault_text or "")
        record = await _finish(golden, run, code, text, _measurement(outcome))
        run_id = run.golden_cycle_id
        summary = {
            "golden_cycle_id": run_id,
            "state": "fault" if record is None else record.state,
            "fault_code": code if record is None else record.fault_code,
            "proposed": outcome.proposed is not None,
            "rms_before_mm": outcome.rms_before_mm,
            "rms_after_mm": outcome.rms_after_mm,
            "drift_max_mm": outcome.drift_max_mm,
            "drift_limit_mm": outcome.drift_limit_mm,
            "drift_alarm": outcome.drift_alarm,
        }
        hub.publish("golden", summary)
        if outcome.drift_alarm:
            _raise_drift_alarm(app, hub, run_id, outcome)

    return job


def _raise_drift_alarm(app: FastAPI, hub: Any, run_id: str, outcome: GoldenOutcome) -> None:
    text = (
        f"golden sample drift {outcome.drift_max_mm:.3f} mm exceeds "
        f"{outcome.drift_limit_mm:.3f} mm (golden cycle {run_id})"
    )
    detail = {
        "golden_cycle_id": run_id,
        "drift_max_mm": outcome.drift_max_mm,
        "drift_limit_mm": outcome.drift_limit_mm,
    }
    log.warning("golden sample drift alarm", **detail)
    alarms = getattr(app.state, "alarms", None)
    if alarms is not None:
        alarms.raise_alarm("golden_drift", text, detail)  # publishes the `alarm` event
    else:  # an app without an alarm book still tells the HMI
        hub.publish("alarm", {"alarm": "golden_drift", "text": text, **detail})


@router.post(
    "/calibration/golden-cycles",
    status_code=status.HTTP_202_ACCEPTED,
    responses={
        409: {"description": "not ready or busy (detail gives the reason)"},
        422: {"description": "bad or missing reference coordinates"},
        503: {"description": "the run could not be stored (nothing was measured)"},
    },
)
async def start_golden_cycle(
    request: Request,
    who: Engineer,
    controller: Controller,
    store: Store,
    golden: Golden,
    body: GoldenCycleRequest | None = None,
) -> GoldenCycleAccepted:
    """Queue a golden-sample cycle (role engineer). It measures the golden sample, proposes a
    calibration and measures the drift; it activates nothing. The run is stored before the
    answer. 409 when not ready or busy."""
    body = body or GoldenCycleRequest()
    if "drift_limit_mm" not in body.model_fields_set:  # the engineer's default, PATCH /config
        body.drift_limit_mm = request.app.state.runtime_config.golden_drift_limit_mm
    sim = request.app.state.hardware.sim
    reference = _reference(body, controller, sim)
    try:
        baseline = await asyncio.to_thread(golden.drift_baseline)
    except PersistenceError as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"cannot read the golden history: {exc}"
        ) from None
    run = _Pending(body.drift_limit_mm, None if baseline is None else baseline.deviations_mm)
    job = _golden_job(run, request.app, golden, controller, sim, reference)
    try:
        # No await between the queueing and this assignment: the job sees its id.
        run.golden_cycle_id = await controller.submit_job(GOLDEN_LABEL, job)
    except NotReady as exc:
        raise _conflict(exc.reason) from None
    try:
        await asyncio.to_thread(
            golden.create_run,
            run.golden_cycle_id,
            requested_by_role=_who(who)["role"],
            requested_by_name=who.name,
            drift_limit_mm=body.drift_limit_mm,
            reference_mm=reference,
            state="running",  # the sequencer task has it already: the cell was ready
        )
    except PersistenceError as exc:
        run.store_error = str(exc)
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"cannot store the golden run: {exc}"
        ) from None
    finally:
        run.stored.set()
    await _audit(store, who, "calibration.golden_cycle", {"golden_cycle_id": run.golden_cycle_id})
    return GoldenCycleAccepted(golden_cycle_id=run.golden_cycle_id)


@router.get("/calibration/golden-cycles")
async def list_golden_cycles(
    _: EngineerReader,
    golden: Golden,
    limit: Annotated[int, Query(ge=1, le=1000)] = DEFAULT_HISTORY,
) -> dict[str, Any]:
    """The golden-run history, newest first: ``{"runs": [{"golden_cycle_id", "state",
    "started_at", "finished_at", "drift_max_mm", "drift_limit_mm", "drift_alarm",
    "rms_before_mm", "rms_after_mm", "activated", "deviations_mm"}], "count"}`` (mm)."""
    records = await asyncio.to_thread(golden.list_runs, limit)
    runs = [r.summary_json() for r in records]
    return {"runs": runs, "count": len(runs)}


@router.get(
    "/calibration/golden-cycles/{golden_cycle_id}",
    responses={404: {"description": "unknown golden cycle"}},
)
async def get_golden_cycle(
    golden_cycle_id: RunId, _: EngineerReader, controller: Controller, golden: Golden
) -> dict[str, Any]:
    """The golden cycle: state (queued, running, done, fault, aborted), the active and proposed
    calibrations' identity, ``parameters`` side by side (``active``, ``active_u``,
    ``proposed``, ``proposed_u``), rms_before_mm / rms_after_mm of the fit, deviations_mm,
    drift_mm, drift_max_mm, drift_limit_mm, drift_alarm, activated, superseded."""
    record = await asyncio.to_thread(golden.get, golden_cycle_id)
    if record is None:
        raise _not_found(golden_cycle_id)
    return record.to_json(_checksum(controller.sequencer.calibration))


@router.post(
    "/calibration/golden-cycles/{golden_cycle_id}/activate",
    responses={
        404: {"description": "unknown golden cycle"},
        409: {"description": "not finished, no proposal, already activated, superseded, busy"},
        503: {"description": "the activation could not be stored (nothing changed)"},
    },
)
async def activate_golden_cycle(
    golden_cycle_id: RunId,
    who: Engineer,
    controller: Controller,
    store: Store,
    hub: Hub,
    runs: Runs,
    golden: Golden,
) -> dict[str, Any]:
    """Activate the golden cycle's proposed calibration (role engineer): every later cycle is
    evaluated with it and records it in its provenance; it stays active across restarts.
    Writes an audit entry. A proposal stored by an earlier run of the service can be activated
    as long as it is not superseded (the calibration active now is the one it was fitted
    from)."""
    record = await asyncio.to_thread(golden.get, golden_cycle_id)
    if record is None:
        raise _not_found(golden_cycle_id)
    active: Calibration | None = controller.sequencer.calibration
    if record.activated:
        raise _conflict(f"golden cycle {golden_cycle_id} was already activated")
    if record.state != "done":
        raise _conflict(f"golden cycle {golden_cycle_id} is {record.state}: nothing to activate")
    if record.proposed_document is None:
        raise _conflict(
            f"golden cycle {golden_cycle_id} proposed no calibration: {record.calibration_error}"
        )
    if record.superseded(_checksum(active)):
        raise _conflict(
            f"golden cycle {golden_cycle_id} is superseded: another calibration was activated "
            "since it ran; run a new golden cycle"
        )
    try:
        proposed = calibration_of(record)
    except CalibrationFileError as exc:
        raise _conflict(f"golden cycle {golden_cycle_id}: {exc}") from None
    program = controller.sequencer.program
    try:
        await controller.activate_calibration(proposed, make_provenance(program, proposed))
    except NotReady as exc:
        raise _conflict(exc.reason) from None
    try:
        await asyncio.to_thread(
            golden.activate,
            golden_cycle_id,
            actor_role=_who(who)["role"],
            actor_name=who.name,
            base_checksum=runs.configured_checksum,
        )
    except PersistenceError as exc:
        # Not durable: put the previous calibration back rather than run with one that a
        # restart would forget (NotReady: a cycle was accepted meanwhile; it records and uses
        # the new calibration, which then stays active until the next restart).
        with contextlib.suppress(NotReady):
            await controller.activate_calibration(active, make_provenance(program, active))
        if isinstance(exc, CycleStateError):  # a concurrent request activated it first
            raise _conflict(str(exc)) from None
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, detail=f"activation not stored: {exc}"
        ) from None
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
