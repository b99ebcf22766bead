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
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from importlib import resources
from typing import Any

import structlog
from fastapi import FastAPI, Request, Response
from fastapi.responses import HTMLResponse, JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from cellctl import __version__
from cellctl.calibration.calfile import Calibration, load_calibration
from cellctl.evaluation.program import load_program
from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.store import ResultStore, make_provenance
from cellctl.service.auth import TokenTable
from cellctl.service.controller import CellController
from cellctl.service.events import EventHub
from cellctl.service.metrics import CONTENT_TYPE_LATEST, ServiceMetrics
from cellctl.service.routers import calibration as calibration_routes
from cellctl.service.routers import cycles, events, health, results, status
from cellctl.service.settings import CellSettings
from drivers.base import Gantry, LaserHead, Scara

log = structlog.get_logger("cellctl.service")

API_PREFIX = "/api/v1"


@dataclass
class CellHardware:
    """The hardware handles the service drives. ``sim``: the SimHardware behind them in
    simulation (enables the /api/v1/sim routes), None on a real cell."""

    gantry: Gantry
    scara: Scara
    laser: LaserHead
    sim: Any = None


def hardware_from_settings(settings: CellSettings) -> CellHardware:
    """The real drivers at the endpoints of ``settings``."""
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
    )


def _make_executor(workers: int) -> Executor:
    if workers == 0:
        return ThreadPoolExecutor(1, thread_name_prefix="evaluation")
    # forkserver: the service process runs threads (SimHardware, to_thread); fork is unsafe
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("forkserver"))


SECURITY_HEADERS = {
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Resource-Policy": "same-origin",
    "Cache-Control": "no-store",
}
# /docs loads Swagger UI from its CDN; every other page is same-origin only.
CSP = "default-src 'self'; style-src 'self' 'unsafe-inline'; script-src 'self' 'unsafe-inline'"


class BodyLimit:
    """ASGI middleware: 413 for a request body larger than ``max_bytes`` (declared or sent)."""

    def __init__(self, app: ASGIApp, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > self.max_bytes
                except ValueError:
                    too_big = True
                if too_big:
                    await self._reject(scope, receive, send)
                    return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge
            return message

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await self._reject(scope, receive, send)

    async def _reject(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = JSONResponse(
            {"detail": f"request body larger than {self.max_bytes} bytes"}, status_code=413
        )
        await response(scope, receive, send)


class _TooLarge(Exception):
    pass


def create_app(
    settings: CellSettings,
    hardware: CellHardware | None = None,
    *,
    calibration: Calibration | None = None,
    sequencer_factory: Callable[..., Any] | None = None,
) -> FastAPI:
    """The cell service. ``hardware`` None: the real drivers from ``settings``. ``calibration``
    None: ``settings.calibration`` (path or bundled name) or none. ``sequencer_factory``:
    builds the sequencer (default :class:`cellctl.sequencer.Sequencer`)."""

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
        engine = make_engine(settings.db_url)
        await asyncio.to_thread(upgrade, engine)
        store = ResultStore(engine)
        aborted = await asyncio.to_thread(store.abort_running, "service restarted mid-cycle")
        if aborted:
            log.warning("interrupted cycles aborted", cycle_ids=aborted)
        executor = _make_executor(settings.evaluation_workers)
        hub = EventHub()
        metrics: ServiceMetrics = app.state.metrics
        holder: dict[str, CellController] = {}

        async def on_event(event: dict[str, Any]) -> None:
            if "c" in holder:
                await holder["c"].on_sequencer_event(event)

        async def on_outcome(outcome: Any) -> None:
            await holder["c"].on_outcome(outcome)

        factory = sequencer_factory or Sequencer
        sequencer = factory(
            hw.gantry,
            hw.scara,
            hw.laser,
            program=program,
            calibration=cal,
            on_event=on_event,
            on_outcome=on_outcome,
            executor=executor,
        )

        controller = CellController(
            store=store,
            sequencer=sequencer,
            hub=hub,
            metrics=metrics,
            provenance=make_provenance(program, cal),
        )
        holder["c"] = controller
        app.state.controller = controller
        app.state.store = store
        app.state.hub = hub
        app.state.hardware = hw
        tasks = [
            asyncio.create_task(controller.supervise(), name="sequencer"),
            asyncio.create_task(controller.heartbeat_loop(), name="heartbeat"),
        ]
        log.info(
            "service started",
            program=program.name,
            calibration=None if cal is None else cal.name,
            simulation=settings.simulation,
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
            for dev in (hw.laser, hw.scara, hw.gantry):
                with contextlib.suppress(Exception):
                    await dev.close()
            executor.shutdown(wait=False, cancel_futures=True)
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

    @app.middleware("http")
    async def security_headers(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        response = await call_next(request)
        for name, value in SECURITY_HEADERS.items():
            response.headers.setdefault(name, value)
        path = request.url.path
        if not (path.startswith("/docs") or path.startswith("/redoc")):
            response.headers.setdefault("Content-Security-Policy", CSP)
        return response

    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)

    for module in (health, status, cycles, results, events, calibration_routes):
        app.include_router(module.router, prefix=API_PREFIX)
    if settings.simulation:
        from cellctl.service import sim_routes

        app.include_router(sim_routes.router, prefix=API_PREFIX)

    @app.get("/metrics", include_in_schema=False)
    async def metrics_endpoint(request: Request) -> Response:
        m: ServiceMetrics = request.app.state.metrics
        return Response(m.render(), media_type=CONTENT_TYPE_LATEST)

    index = (resources.files("cellctl.service") / "static" / "index.html").read_text("utf-8")

    @app.get("/", include_in_schema=False)
    async def hmi() -> HTMLResponse:
        return HTMLResponse(index)

    return app
