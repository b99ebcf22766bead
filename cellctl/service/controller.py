"""The cell controller behind the REST routers: one supervised sequencer task, the cycle queue
(length 1), the heartbeat, the flat status and the events.

Ordering rule (issue 5): a result is committed (``ResultStore.finish_cycle`` returned) before it
is visible anywhere. While a cycle's result is not committed, ``/status`` keeps that cycle as the
current one with state ``running`` and ``ready`` false, whatever the sequencer's own state, and
the sequencer's events are forwarded without any decision or evaluation in them; ``last_*``
fields and the ``result`` event change only after the commit.

Blocking calls (the database) run in worker threads; the evaluation runs in the sequencer's
executor (a process pool), never in the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import structlog

from cellctl.persistence.errors import PersistenceError
from cellctl.persistence.store import CycleRecord, ResultStore
from cellctl.sequencer.faults import FaultCode, ResetRefused, fault_from_exception
from cellctl.sequencer.state import CellState
from cellctl.service.alarms import AlarmBook
from cellctl.service.events import EventHub
from cellctl.service.metrics import ServiceMetrics
from drivers.base import LinkState

if TYPE_CHECKING:
    from cellctl.evaluation.program import PartProgram

log = structlog.get_logger("cellctl.service")

HEARTBEAT_PERIOD_S = 0.25
HEARTBEAT_EVENT_TICKS = 4  # a heartbeat event once a second
LINK_NAMES = ("plc", "scara", "laser", "camera")
ABSENT = "absent"
FAULT_TEXT_MAX = 200  # keeps /status well under 600 bytes with 36-char ids
ID_MAX = 64
RESTART_DELAY_S = 1.0
#: While no command runs, the devices' statuses are checked this often (a latched alarm or an
#: open door takes the cell out of ready without waiting for the next trigger).
IDLE_CHECK_PERIOD_S = 0.5
#: Keys of sequencer events that could carry a decision before its commit: never forwarded.
_WITHHELD = frozenset({"decision", "evaluation", "result", "features", "outcome"})


class NotReady(Exception):
    """The cell cannot take a cycle (or a reset) now; ``reason`` says why (HTTP 409)."""

    def __init__(self, reason: str):
        super().__init__(reason)
        self.reason = reason


@dataclass
class _Current:
    cycle_id: str
    part_id: str
    started: float = field(default_factory=time.monotonic)
    cancel_requested: bool = False
    job: bool = False  # a service job (golden cycle): no part result to commit


#: A service job run on the sequencer task: awaited with "cancelled before it started".
Job = Callable[[bool], Awaitable[None]]


@dataclass(frozen=True)
class _Command:
    kind: str  # "cycle" | "reset" | "job"
    cycle_id: str = ""
    part_id: str = ""
    job: Job | None = None


class CellController:
    """Owns the command queue and the status of one cell. ``sequencer`` follows
    cellctl.sequencer.Sequencer (state, fault_code, fault_text, step, home(), reset(),
    run_cycle(), cancel())."""

    def __init__(
        self,
        *,
        store: ResultStore,
        sequencer: Any,
        hub: EventHub,
        metrics: ServiceMetrics,
        provenance: dict[str, Any],
        connect: Callable[[], Any] | None = None,
        program: PartProgram | None = None,
        hardware: Any = None,
        measurement: str = "point",
        alarms: AlarmBook | None = None,
    ):
        self.store = store
        self.sequencer = sequencer
        self.hub = hub
        self.metrics = metrics
        self.provenance = provenance
        self._connect = connect
        self.program = program
        self.measurement = measurement
        self.alarms = alarms
        self._hardware = hardware
        self.heartbeat = 0
        self._step: dict[str, Any] | None = None
        self._links: dict[str, str] = self.sample_links()
        self._commands: asyncio.Queue[_Command] = asyncio.Queue(maxsize=1)
        self._current: _Current | None = None
        self._resetting = False
        self._starting = True
        self._lock = asyncio.Lock()
        self._keys: dict[str, str] = {}  # idempotency key -> cycle id (this process)
        self._last: CycleRecord | None = None
        self._service_fault: tuple[int, str] | None = None
        self._last_status: dict[str, Any] | None = None
        self._committed: CycleRecord | None = None

    # ------------------------------------------------------------------ status

    def _state(self) -> str:
        state = self.sequencer.state
        return str(state.value if isinstance(state, CellState) else state)

    def status(self) -> dict[str, Any]:
        """The flat ``/api/v1/status`` object (< 600 bytes)."""
        cur = self._current
        last = self._last
        if cur is not None:
            state, code, text = CellState.RUNNING.value, 0, ""
        elif self._service_fault is not None:
            state, (code, text) = CellState.FAULT.value, self._service_fault
        else:
            state = self._state()
            code = int(self.sequencer.fault_code or 0)
            text = str(self.sequencer.fault_text or "")
        ready = (
            state == CellState.READY.value
            and cur is None
            and not self._resetting
            and not self._starting
            and self._commands.empty()
        )
        return {
            "state": state,
            "ready": ready,
            "cycle_id": cur.cycle_id if cur else None,
            "part_id": cur.part_id if cur else None,
            "last_cycle_id": last.cycle_id if last else None,
            "last_part_id": last.part_id if last else None,
            "last_decision": last.decision if last else None,
            "fault_code": code,
            "fault_text": text[:FAULT_TEXT_MAX],
            "heartbeat": self.heartbeat,
        }

    def _publish_status(self, force: bool = False) -> None:
        snap = self.status()
        without_hb = {k: v for k, v in snap.items() if k != "heartbeat"}
        if force or without_hb != self._last_status:
            self._last_status = without_hb
            self.metrics.set_state(snap["state"])
            self.hub.publish("status", snap)

    async def on_sequencer_event(self, event: dict[str, Any]) -> None:
        """The sequencer's ``on_event``: step progress and state changes, decision withheld."""
        data = {k: v for k, v in event.items() if k not in _WITHHELD}
        if self._current is not None:
            data.setdefault("cycle_id", self._current.cycle_id)
        if data.get("type") == "step":
            self._step = {k: data.get(k) for k in ("cycle_id", "step", "index", "total")}
        self.hub.publish("step", data)
        self._publish_status()

    # ------------------------------------------------------------------ commands

    async def submit_cycle(self, part_id: str, idempotency_key: str | None) -> tuple[str, bool]:
        """Accept a cycle: (cycle_id, created). A repeated ``idempotency_key`` returns the same
        cycle without running it again. :class:`NotReady` when the cell cannot take it."""
        async with self._lock:
            if idempotency_key is not None and idempotency_key in self._keys:
                return self._keys[idempotency_key], False
            self._check_ready()
            record = await asyncio.to_thread(
                self.store.create_cycle,
                part_id=part_id,
                idempotency_key=idempotency_key,
                provenance=self.provenance,
            )
            if idempotency_key is not None:
                self._keys[idempotency_key] = record.cycle_id
            if record.state != "running" or record.part_id != part_id:
                # the key was used in an earlier life of the service: same cycle, no new run
                return record.cycle_id, False
            self._current = _Current(record.cycle_id, part_id)
            self._commands.put_nowait(_Command("cycle", record.cycle_id, part_id))
        log.info("cycle accepted", cycle_id=record.cycle_id, part_id=part_id)
        self.hub.publish("cycle", {"cycle_id": record.cycle_id, "part_id": part_id})
        self._publish_status()
        return record.cycle_id, True

    def _check_ready(self) -> None:
        status = self.status()
        if not status["ready"]:
            if self._current is not None:
                raise NotReady(f"busy: cycle {self._current.cycle_id} is running")
            if status["fault_code"]:
                raise NotReady(
                    f"not ready: state {status['state']}, fault {status['fault_code']} "
                    f"({status['fault_text']}); reset first"
                )
            raise NotReady(f"not ready: state {status['state']}")

    async def submit_job(self, label: str, job: Job) -> str:
        """Queue ``job`` (e.g. a golden-sample cycle) on the one sequencer task, exactly like a
        cycle: NotReady when the cell cannot take it. Returns the job's id; while it runs,
        /status shows it as the current cycle with ``part_id`` = ``label``. The sequencer's
        ``on_outcome`` commits no part result for it (it is not a part)."""
        async with self._lock:
            self._check_ready()
            job_id = str(uuid.uuid4())
            self._current = _Current(job_id, label, job=True)
            self._commands.put_nowait(_Command("job", job_id, label, job))
        log.info("job accepted", cycle_id=job_id, label=label)
        self._publish_status()
        return job_id

    async def activate_calibration(self, calibration: Any, provenance: dict[str, Any]) -> None:
        """Make ``calibration`` the sequencer's active one and ``provenance`` the one recorded
        with every later cycle. NotReady while a cycle or command is under way, so that no
        accepted cycle records one calibration and is evaluated with another."""
        async with self._lock:
            if self._current is not None or self._resetting or not self._commands.empty():
                raise NotReady("busy: a cycle or a reset is under way")
            try:
                self.sequencer.activate_calibration(calibration)
            except Exception as exc:  # IllegalTransition: homing
                raise NotReady(f"not now: {exc}") from None
            self.provenance = provenance
        log.info("calibration activated", calibration=getattr(calibration, "name", None))

    async def request_reset(self) -> None:
        """Queue a reset of the cell (NotReady while a cycle runs or a command is queued)."""
        async with self._lock:
            if self._current is not None:
                raise NotReady(f"busy: cycle {self._current.cycle_id} is running; cancel it")
            if self._resetting or not self._commands.empty():
                raise NotReady("busy: a reset is already under way")
            self._resetting = True
            self._commands.put_nowait(_Command("reset"))
        self._publish_status()

    def cancel(self, cycle_id: str) -> bool:
        """Request cancellation of ``cycle_id``; False when it is not the current cycle."""
        cur = self._current
        if cur is None or cur.cycle_id != cycle_id:
            return False
        cur.cancel_requested = True
        self.sequencer.cancel()
        log.info("cycle cancel requested", cycle_id=cycle_id)
        return True

    # ------------------------------------------------------------------ tasks

    async def heartbeat_loop(self) -> None:
        """Increments the heartbeat every :data:`HEARTBEAT_PERIOD_S` (>= once a second); every
        :data:`HEARTBEAT_EVENT_TICKS` ticks (1 s) publishes a ``heartbeat`` event. Samples the
        link states every tick (attribute reads, no I/O) and publishes ``links`` on change."""
        while True:
            await asyncio.sleep(HEARTBEAT_PERIOD_S)
            self.heartbeat += 1
            self.metrics.heartbeat.set(self.heartbeat)
            self.metrics.event_subscribers.set(self.hub.subscribers)
            if self.heartbeat % HEARTBEAT_EVENT_TICKS == 0:
                self.hub.publish("heartbeat", {"heartbeat": self.heartbeat})
            try:
                links = self.sample_links()
            except Exception:  # a display path: never stop the heartbeat
                log.exception("link sampling failed")
                continue
            if links != self._links:
                self._links = links
                log.info("link states changed", **links)
                self.hub.publish("links", dict(links))

    # ------------------------------------------------------------------ HMI view

    def sample_links(self) -> dict[str, str]:
        """The link state of each device now, read from the drivers' own state (no I/O):
        ``{"plc", "scara", "laser", "camera"}`` -> a :class:`~drivers.base.LinkState` value
        or ``"absent"`` (no such device: the camera on a point-measuring cell)."""
        hw = self._hardware
        if hw is None:
            return dict.fromkeys(LINK_NAMES, ABSENT)
        camera = getattr(hw, "camera", None) if self.measurement == "sweep" else None
        return {
            "plc": link_state_of(getattr(hw, "gantry", None)),
            "scara": link_state_of(getattr(hw, "scara", None)),
            "laser": link_state_of(getattr(hw, "laser", None)),
            "camera": link_state_of(camera),
        }

    def links(self) -> dict[str, str]:
        """The link states as last sampled (at most :data:`HEARTBEAT_PERIOD_S` old)."""
        return dict(self._links)

    def step(self) -> dict[str, Any] | None:
        """The running cycle's step ``{"cycle_id", "step", "index", "total"}`` from the
        sequencer's last step event, or None between cycles."""
        if self._current is None or self._step is None:
            return None
        if self._step.get("cycle_id") != self._current.cycle_id:
            return None
        return dict(self._step)

    def cell(self) -> dict[str, Any]:
        """The HMI's detailed live view (``GET /api/v1/cell``; not the PLC's status)."""
        status = self.status()
        provenance = self.provenance or {}
        cal = provenance.get("calibration")
        program = provenance.get("program") or {}
        return {
            "state": status["state"],
            "ready": status["ready"],
            "cycle_id": status["cycle_id"],
            "part_id": status["part_id"],
            "fault_code": status["fault_code"],
            "fault_text": status["fault_text"],
            "heartbeat": status["heartbeat"],
            "step": self.step(),
            "links": self.links(),
            "calibration": None
            if not cal
            else {"name": cal.get("name"), "checksum": cal.get("checksum")},
            "program": {"name": program.get("name"), "version": program.get("version")},
            "measurement": self.measurement,
            "alarms": [] if self.alarms is None else self.alarms.active(),
        }

    async def supervise(self) -> None:
        """The one sequencer task: restarted after an unexpected crash (logged)."""
        first = True
        while True:
            try:
                await self._run(first)
            except asyncio.CancelledError:
                raise
            except Exception:
                log.exception("sequencer task crashed; restarting")
                self._service_fault = (int(FaultCode.INTERNAL), "sequencer task crashed")
                self._publish_status()
                await asyncio.sleep(RESTART_DELAY_S)
            first = False

    async def _run(self, first: bool) -> None:
        if first:
            try:
                if self._connect is not None:
                    await self._connect()
                await self.sequencer.home()
            except Exception as exc:  # the sequencer reports its own fault; log the cause
                log.warning("start-up homing failed", error=str(exc))
            finally:
                self._starting = False
                self._publish_status(force=True)
        while True:
            try:
                command = await asyncio.wait_for(self._commands.get(), IDLE_CHECK_PERIOD_S)
            except TimeoutError:
                await self._watch_idle()
                continue
            if command.kind == "reset":
                await self._do_reset()
            elif command.kind == "job":
                await self._do_job(command)
            else:
                await self._do_cycle(command)
            self._publish_status()

    async def _watch_idle(self) -> None:
        """Between commands: let the sequencer look for a latched alarm or an open interlock
        (it faults the cell with the specific code). On this task, so it never overlaps a
        cycle or a reset."""
        watch = getattr(self.sequencer, "watch_idle", None)
        if watch is None or self._current is not None or self._resetting:
            return
        try:
            await watch()
        except Exception as exc:  # a display path: the next cycle checks everything again
            log.warning("idle device check failed", error=str(exc))
        self._publish_status()

    async def _do_reset(self) -> None:
        try:
            self._service_fault = None
            await self.sequencer.reset()
            log.info("reset done", state=self._state())
        except ResetRefused as exc:
            log.warning("reset refused", error=str(exc), code=int(exc.code))
        except Exception as exc:
            log.warning("reset failed", error=str(exc))
        finally:
            self._resetting = False

    async def _do_job(self, command: _Command) -> None:
        cur = self._current
        assert cur is not None and cur.cycle_id == command.cycle_id and command.job is not None
        try:
            await command.job(cur.cancel_requested)
        except Exception:  # the job records its own failure; never kill the sequencer task
            log.exception("job failed", cycle_id=cur.cycle_id, label=cur.part_id)
        finally:
            self._current = None
            self._step = None

    async def _do_cycle(self, command: _Command) -> None:
        cur = self._current
        assert cur is not None and cur.cycle_id == command.cycle_id
        self._committed = None
        try:
            if cur.cancel_requested:
                text = FaultCode.CANCELLED.text
                await self._commit(cur.cycle_id, _fault_args(FaultCode.CANCELLED, text))
            else:
                outcome_args = await self._run_sequencer(cur)
                if self._committed is None:  # on_outcome was not reached or could not commit
                    await self._commit(cur.cycle_id, outcome_args)
        finally:
            record = self._committed
            if record is not None:
                self._last = record
            self._current = None
            self._step = None
        self.metrics.cycle_seconds.observe(time.monotonic() - cur.started)
        if record is not None:
            self.metrics.cycles.labels(state=record.state, decision=str(record.decision)).inc()
            log.info(
                "cycle finished",
                cycle_id=record.cycle_id,
                state=record.state,
                decision=record.decision,
                fault_code=record.fault_code,
            )
            self.hub.publish("result", _result_event(record))

    async def on_outcome(self, outcome: Any) -> None:
        """The sequencer's ``on_outcome``: commits the result while the cell is still
        ``running`` (so nothing reports ready before the result is stored). A
        PersistenceError propagates: the sequencer then ends the cycle in fault. A service
        job (golden cycle) has no part result: nothing is committed for it."""
        cur = self._current
        if cur is not None and cur.job and cur.cycle_id == outcome.cycle_id:
            return
        args = self._outcome_args(outcome)
        self._committed = await asyncio.to_thread(self.store.finish_cycle, outcome.cycle_id, **args)

    def _outcome_args(self, outcome: Any) -> dict[str, Any]:
        timings = dict(outcome.timings or {})
        if "overhead_s" in timings:
            with contextlib.suppress(TypeError, ValueError):
                self.metrics.overhead_seconds.observe(float(timings["overhead_s"]))
        evaluation = outcome.evaluation
        return {
            "state": outcome.state,
            "decision": outcome.decision if outcome.state == "done" else None,
            "fault_code": int(outcome.fault_code),
            "fault_text": str(outcome.fault_text or ""),
            "result": evaluation.to_json() if evaluation is not None else None,
            "raw_measurements": _plain(outcome.raw_measurements),
            "timings": timings or None,
        }

    async def _run_sequencer(self, cur: _Current) -> dict[str, Any]:
        try:
            outcome = await self.sequencer.run_cycle(cur.cycle_id, cur.part_id)
        except Exception as exc:  # not ready after all, or a bug: never lose the cycle
            code, text = fault_from_exception(exc)
            log.exception("run_cycle raised", cycle_id=cur.cycle_id)
            return _fault_args(code, text)
        return self._outcome_args(outcome)

    async def _commit(self, cycle_id: str, args: dict[str, Any]) -> None:
        try:
            self._committed = await asyncio.to_thread(self.store.finish_cycle, cycle_id, **args)
            return
        except PersistenceError as exc:
            log.error("cannot commit the result", cycle_id=cycle_id, error=str(exc))
            error = exc
        # The result is not durable: report a fault, never its decision.
        text = f"{FaultCode.PERSISTENCE_FAILED.text}: {error}"
        self._service_fault = (int(FaultCode.PERSISTENCE_FAILED), text)
        fallback = {**args, **_fault_args(FaultCode.PERSISTENCE_FAILED, text)}
        fallback["raw_measurements"] = args.get("raw_measurements")
        with contextlib.suppress(PersistenceError):
            self._committed = await asyncio.to_thread(self.store.finish_cycle, cycle_id, **fallback)


def _fault_args(code: FaultCode, text: str) -> dict[str, Any]:
    return {
        "state": "fault",
        "decision": None,
        "fault_code": int(code),
        "fault_text": text,
        "result": None,
        "raw_measurements": None,
        "timings": None,
    }


def _plain(raw: Any) -> dict[str, list[float]] | None:
    if not raw:
        return None
    return {str(k): [float(c) for c in v] for k, v in dict(raw).items()}


def _result_event(record: CycleRecord) -> dict[str, Any]:
    return {
        "cycle_id": record.cycle_id,
        "part_id": record.part_id,
        "state": record.state,
        "decision": record.decision,
        "fault_code": record.fault_code,
        "fault_text": record.fault_text,
    }


def link_state_of(device: Any) -> str:
    """A device's link state from its driver, without I/O: the Modbus drivers'
    ``link_state``, the laser head's ``link``, a camera's ``connected``; ``"absent"`` for
    None. A driver that reports none of these is taken as connected (it has no link to lose,
    e.g. an in-process device)."""
    if device is None:
        return ABSENT
    for name in ("link_state", "link"):
        value = getattr(device, name, None)
        if isinstance(value, LinkState):
            return value.value
        state = getattr(value, "state", None)  # a ModbusLink object
        if isinstance(state, LinkState):
            return state.value
    connected = getattr(device, "connected", None)
    if isinstance(connected, bool):
        return LinkState.CONNECTED.value if connected else LinkState.DISCONNECTED.value
    return LinkState.CONNECTED.value
