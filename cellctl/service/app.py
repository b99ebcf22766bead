"""The FastAPI application factory :func:`create_app` and its lifespan.

The lifespan owns every resource: the hardware handles (connected at start, closed at the end),
the :class:`~cellctl.persistence.ResultStore` (migrated to head; cycles left ``running`` by a
crash become ``aborted``), the evaluation process pool, the sequencer as ONE supervised task, the
heartbeat task and the events hub. Routers stay thin: they read ``request.app.state``.
"""

from __future__ import annotations

import asyncio
import contextlib
import multiprocessing
import os
from collections.abc import AsyncIterator, Callable, Mapping
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from typing import Any

import structlog
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.datastructures import MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from cellctl import __version__
from cellctl.calibration.calfile import Calibration, load_calibration
from cellctl.evaluation.program import load_program
from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.store import ResultStore, make_provenance
from cellctl.service import plc_reset
from cellctl.service.alarms import AlarmBook
from cellctl.service.auth import TokenTable, install_openapi_errors
from cellctl.service.controller import CellController
from cellctl.service.events import EventHub
from cellctl.service.metrics import CONTENT_TYPE_LATEST, ServiceMetrics
from cellctl.service.orphans import exit_with_service
from cellctl.service.read_pool import ReadPool
from cellctl.service.routers import alarms as alarm_routes
from cellctl.service.routers import calibration as calibration_routes
from cellctl.service.routers import cell, cycles, events, health, results, session, spc, status
from cellctl.service.routers import config as config_routes
from cellctl.service.routers.deps import validation_error_answer
from cellctl.service.runtime_config import RuntimeConfig
from cellctl.service.settings import CellSettings, SettingsError
from cellctl.vision.sensor_calibration import SensorCalibration, sensor_calibration_of
from drivers.base import Camera, Gantry, LaserHead, Scara

log = structlog.get_logger("cellctl.service")

API_PREFIX = "/api/v1"


@dataclass
class CellHardware:
    """The hardware handles the service drives. ``sim``: the SimHardware behind them in
    simulation (enables the /api/v1/sim routes), None on a real cell. ``camera``: the laser
    head's CCD, needed by ``measurement = "sweep"`` (None: point readings only)."""

    gantry: Gantry
    scara: Scara
    laser: LaserHead
    sim: Any = None
    camera: Camera | None = None


def hardware_from_settings(settings: CellSettings) -> CellHardware:
    """The real drivers at the endpoints of ``settings``; with ``measurement = "sweep"`` also
    the head's GenICam camera of ``[camera]`` (nothing is opened here: a missing producer file
    or device is reported when the camera connects, at homing)."""
    camera: Camera | None = None
    if settings.measurement == "sweep":
        from drivers.camera import GenICamCamera

        cam = settings.camera
        if not cam.cti_file:
            raise SettingsError(
                'camera.cti_file: measurement = "sweep" needs the GenTL producer of the camera'
            )
        camera = GenICamCamera(cam.cti_file, device=cam.device, exposure_us=cam.exposure_us)
    from drivers.gantry import ModbusGantry, SoftLimits
    from drivers.laser_head import SerialLaserHead, SerialLaserSettings
    from drivers.modbus import ModbusTiming
    from drivers.scara import ModbusScara

    g, s, las = settings.gantry, settings.scara, settings.laser
    limits = None
    if g.soft_limits_x_mm and g.soft_limits_y_mm and g.soft_limits_z_mm:
        limits = SoftLimits(
            x_mm=g.soft_limits_x_mm,
            y_mm=g.soft_limits_y_mm,
            z_mm=g.soft_limits_z_mm,
            r_deg=g.soft_limits_r_deg or (-180.0, 180.0),
        )
    return CellHardware(
        gantry=ModbusGantry(
            g.host,
            g.port,
            device_id=g.device_id,
            soft_limits=limits,
            max_skew_mm=g.max_skew_mm,
            timing=ModbusTiming(request_timeout_s=g.request_timeout_s),
        ),
        scara=ModbusScara(
            s.host,
            s.port,
            device_id=s.device_id,
            timing=ModbusTiming(request_timeout_s=s.request_timeout_s),
        ),
        laser=SerialLaserHead(
            SerialLaserSettings(las.port, baudrate=las.baudrate, latency_s=las.latency_s)
        ),
        camera=camera,
    )


SWEEP_WORKERS = 2
"""Workers of the sweep cycle's pool: a frame's extraction never queues behind a feature fit."""


def _make_executor(workers: int, threads: int = 1) -> Executor:
    if workers == 0:
        return ThreadPoolExecutor(threads, thread_name_prefix="evaluation")
    # forkserver: the service process runs threads (SimHardware, to_thread); fork is unsafe
    return ProcessPoolExecutor(
        workers,
        mp_context=multiprocessing.get_context("forkserver"),
        initializer=exit_with_service,
        initargs=(os.getpid(),),
    )


SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Cache-Control": "no-store",
}
# /docs loads Swagger UI from its CDN; every other page is same-origin only.
CSP = "default-src 'self'; style-src 'self' 'unsafe-inline'; script-src 'self' 'unsafe-inline'"


class SecurityHeaders:
    """ASGI middleware: the security headers on every answer (errors, static files and
    streams included), and the same-origin CSP everywhere but on ``/docs`` (Swagger UI loads
    from its CDN). Pure ASGI rather than ``@app.middleware("http")``: Starlette's
    BaseHTTPMiddleware runs every request through an extra task and memory stream, which cost
    the PLC's ``/status`` poll measurable latency (docs/benchmarks.md)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope.get("path", "")
        with_csp = not (path.startswith("/docs") or path.startswith("/redoc"))

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = MutableHeaders(scope=message)
                for name, value in SECURITY_HEADERS.items():
                    headers.setdefault(name, value)
                if with_csp:
                    headers.setdefault("Content-Security-Policy", CSP)
            await send(message)

        await self.app(scope, receive, send_with_headers)


class BodyLimit:
    """ASGI middleware: 413 for a request body larger than ``max_bytes`` (declared or sent)."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        has_body = False
        for name, value in scope.get("headers", []):
            if name == b"transfer-encoding":
                has_body = True
            elif name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = self.max_bytes + 1
                if declared > self.max_bytes:
                    await self._reject(scope, receive, send)
                    return
                has_body = has_body or declared > 0
        if not has_body:  # GET /status and the like: untouched
            await self.app(scope, receive, send)
            return
        # Read the (small) body here, before the app: an exception raised from inside the
        # app's receive would reach FastAPI wrapped (a 400), not as a 413.
        chunks: list[bytes] = []
        seen = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunks.append(message.get("body", b""))
            seen += len(chunks[-1])
            if seen > self.max_bytes:
                await self._reject(scope, receive, send)
                return
            if not message.get("more_body", False):
                break
        replay: list[Message] = [{"type": "http.request", "body": b"".join(chunks)}]

        async def buffered() -> Message:
            return replay.pop() if replay else await receive()

        await self.app(scope, buffered, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = JSONResponse(
            {"detail": f"request body larger than {self.max_bytes} bytes"},
            status_code=413,
            headers={**SECURITY_HEADERS, "Content-Security-Policy": CSP},  # outside that middleware
        )
        await response(scope, receive, send)


def create_app(
    settings: CellSettings,
    hardware: CellHardware | None = None,
    *,
    calibration: Calibration | None = None,
    sequencer_factory: Callable[..., Any] | None = None,
    sensor: SensorCalibration | None = None,
    sweep_plan: Mapping[str, float] | None = None,
) -> FastAPI:
    """The cell service. ``hardware`` None: the real drivers from ``settings``. ``calibration``
    None: ``settings.calibration`` (path or bundled name) or none. ``sequencer_factory``:
    builds the sequencer (default :class:`cellctl.sequencer.Sequencer`, or with
    ``settings.measurement == "sweep"`` a :class:`~cellctl.sequencer.sweep.SweepSequencer` on
    ``hardware.camera``). ``sensor``: the sweep cycle's sensor calibration (None: the active
    calibration's ``"sensor"`` section). ``sweep_plan``: SweepSequencer's sweep-plan keywords
    (mm: ``flange_step_mm``, ``pad_step_mm`` ...; None: ``settings.sweep_keywords()``, the
    ``[sweep]`` plan and ``camera.grab_timeout_s``). A sweep service without
    a camera or a sensor calibration refuses to start with a SettingsError."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from cellctl.sequencer.cycle import Sequencer

        hw = hardware if hardware is not None else hardware_from_settings(settings)
        program = load_program(settings.program)
        cal = calibration
        if cal is None and settings.calibration:
            cal = load_calibration(settings.calibration)
        if cal is None:
            log.warning("no calibration: evaluating WITHOUT gantry compensation")
        sweep = settings.measurement == "sweep"
        sensor_cal = sensor
        if sweep:
            if hw.camera is None:
                raise SettingsError('measurement = "sweep" but the hardware has no camera')
            if sensor_cal is None and cal is not None:
                sensor_cal = sensor_calibration_of(cal)
            if sensor_cal is None:
                raise SettingsError(
                    'measurement = "sweep" needs a sensor calibration: the active calibration '
                    "has no 'sensor' section and none was given"
                )
        engine = make_engine(settings.db_url)
        await asyncio.to_thread(upgrade, engine)
        store = ResultStore(engine)
        aborted = await asyncio.to_thread(store.abort_running, "service restarted mid-cycle")
        if aborted:
            log.warning("interrupted cycles aborted", cycle_ids=aborted)
        # Golden runs cut short end aborted; an activated golden proposal is active again
        # (docs/rest-api.md, "Golden history and restarts").
        cal = await calibration_routes.on_startup(app, store, cal)
        workers = settings.evaluation_workers
        if sweep:  # 0 stays "in threads", but two of them
            workers = 0 if workers == 0 else max(workers, SWEEP_WORKERS)
        executor = _make_executor(workers, threads=SWEEP_WORKERS if sweep else 1)
        hub = EventHub()
        metrics: ServiceMetrics = app.state.metrics
        holder: dict[str, CellController] = {}

        async def on_event(event: dict[str, Any]) -> None:
            if "c" in holder:
                await holder["c"].on_sequencer_event(event)

        async def on_outcome(outcome: Any) -> None:
            await holder["c"].on_outcome(outcome)

        common: dict[str, Any] = {
            "program": program,
            "calibration": cal,
            "on_event": on_event,
            "on_outcome": on_outcome,
            "executor": executor,
        }
        if sequencer_factory is not None:
            sequencer = sequencer_factory(hw.gantry, hw.scara, hw.laser, **common)
        elif sweep:
            from cellctl.sequencer.sweep import SweepSequencer

            assert hw.camera is not None  # checked above
            sequencer = SweepSequencer(
                hw.gantry,
                hw.scara,
                hw.laser,
                hw.camera,
                sensor=sensor_cal,
                **common,
                **dict(sweep_plan if sweep_plan is not None else settings.sweep_keywords()),
            )
        else:
            sequencer = Sequencer(hw.gantry, hw.scara, hw.laser, **common)

        controller = CellController(
            store=store,
            sequencer=sequencer,
            hub=hub,
            metrics=metrics,
            provenance=make_provenance(program, cal),
            program=program,
            hardware=hw,
            measurement=settings.measurement,
            alarms=app.state.alarms,
        )
        app.state.alarms.attach(hub)
        holder["c"] = controller
        app.state.controller = controller
        app.state.runtime_config.apply(sequencer)  # settings.uncertain_policy
        app.state.store = store
        reads = ReadPool(store, settings.db_url, settings.effective_read_workers)
        await reads.warm_up()
        app.state.reads = reads
        app.state.hub = hub
        app.state.hardware = hw
        tasks = [
            asyncio.create_task(controller.supervise(), name="sequencer"),
            asyncio.create_task(controller.heartbeat_loop(), name="heartbeat"),
        ]
        # The gantry PLC's reset-request bit resets the cell like POST /reset.
        plc_reset_task = plc_reset.start_watcher(controller, hw.gantry, store)
        if plc_reset_task is not None:
            tasks.append(plc_reset_task)
        log.info(
            "service started",
            program=program.name,
            calibration=None if cal is None else cal.name,
            simulation=settings.simulation,
            measurement=settings.measurement,
        )
        try:
            yield
        finally:
            hub.close()
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            with contextlib.suppress(Exception):
                await sequencer.close()
            devices: list[Any] = [hw.laser, hw.scara, hw.gantry]
            if hw.camera is not None:
                devices.insert(0, hw.camera)
            for dev in devices:
                with contextlib.suppress(Exception):
                    await dev.close()
            executor.shutdown(wait=False, cancel_futures=True)
            await asyncio.to_thread(reads.close)  # before the engine: see ReadPool.close
            await asyncio.to_thread(engine.dispose)
            log.info("service stopped")

    app = FastAPI(
        title="cellctl cell service",
        version=__version__,
        lifespan=lifespan,
        description="Inspection cell controller: trigger cycles, poll status, read results.",
    )
    app.state.settings = settings
    app.state.tokens = TokenTable(settings.tokens)
    app.state.metrics = ServiceMetrics()
    app.state.golden_runs = calibration_routes.GoldenRuns()
    app.state.runtime_config = RuntimeConfig.from_settings(settings)
    app.state.alarms = AlarmBook()  # in memory; publishes on the hub once the lifespan runs

    app.add_middleware(SecurityHeaders)
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    for module in (health, status, cycles, results, events, calibration_routes, session, cell):
        app.include_router(module.router, prefix=API_PREFIX)
    for module in (spc, alarm_routes, config_routes):
        app.include_router(module.router, prefix=API_PREFIX)
    if settings.simulation:
        from cellctl.service import sim_routes

        app.include_router(sim_routes.router, prefix=API_PREFIX)

    @app.get("/metrics", include_in_schema=False)
    async def metrics_endpoint(request: Request) -> Response:
        m: ServiceMetrics = request.app.state.metrics
        return Response(m.render(), media_type=CONTENT_TYPE_LATEST)

    static_dir = resources.files("cellctl.service") / "static"
    index = (static_dir / "index.html").read_text("utf-8")

    @app.get("/", include_in_schema=False)
    async def hmi() -> HTMLResponse:
        return HTMLResponse(index)

    # The HMI's scripts and styles: vendored files only, no CDN (the cell has no internet).
    app.mount("/static", StaticFiles(directory=str(static_dir)), name="static")

    install_openapi_errors(app)  # 401/403/413/422 answers in the OpenAPI document
    app.add_exception_handler(RequestValidationError, validation_error_answer)  # NaN: no 500
    return app
