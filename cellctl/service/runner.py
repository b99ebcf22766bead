"""Running the service: ``cellctl serve`` (real hardware) and ``cellctl sim`` (simulated).

Both run uvicorn programmatically (``uvicorn.Server``; uvloop and httptools when installed)
on a socket bound here, so that ``--port 0`` works and the bound port is known: the first
stdout line is one JSON object ``{"url", "host", "port", ...}`` for a machine to read. Logs are
structlog JSON lines on stderr. Token values are printed only by ``cellctl sim`` (its fixed,
public simulation tokens); ``serve`` never prints or logs a token.
"""

from __future__ import annotations

import gc
import importlib.util
import json
import logging
import socket
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import structlog
import uvicorn

from cellctl.service.app import CellHardware, create_app, hardware_from_settings
from cellctl.service.cli import DEFAULT_SIM_DB
from cellctl.service.settings import CellSettings, SettingsError, load_settings, sim_settings


def configure_logging(level: str = "info") -> None:
    """structlog JSON lines on stderr; the standard library's (uvicorn's) records too."""
    numeric = getattr(logging, level.upper(), logging.INFO)
    logging.basicConfig(
        stream=sys.stderr, level=max(numeric, logging.WARNING), format="%(message)s"
    )
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(numeric),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        cache_logger_on_first_use=True,
    )


def _bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _uvicorn_config(app: Any, settings: CellSettings) -> uvicorn.Config:
    fast = importlib.util.find_spec("uvloop") is not None
    return uvicorn.Config(
        app,
        loop="uvloop" if fast else "asyncio",
        http="httptools" if importlib.util.find_spec("httptools") is not None else "h11",
        log_config=None,
        access_log=False,
        lifespan="on",
        timeout_graceful_shutdown=5,
    )


def _announce(sock: socket.socket, extra: dict[str, Any]) -> None:
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    line = {"url": f"http://{shown}:{port}", "host": host, "port": port, **extra}
    sys.stdout.write(json.dumps(line) + "\n")
    sys.stdout.flush()


def serve(settings: CellSettings, hardware: CellHardware | None, **app_kwargs: Any) -> int:
    """Run the service until SIGINT/SIGTERM. Returns the exit code."""
    app = create_app(settings, hardware, **app_kwargs)
    sock = _bind(settings.host, settings.port)
    server = uvicorn.Server(_uvicorn_config(app, settings))
    _quiet_garbage_collector()
    _announce(sock, {"simulation": settings.simulation})
    server.run(sockets=[sock])
    return 0 if server.started else 1


def _quiet_garbage_collector() -> None:
    """Keep the cyclic garbage collector from stalling requests.

    Measured with ``cellctl bench status`` (docs/benchmarks.md): full collections walking every
    object of the imported stack (numpy, scipy, SQLAlchemy, FastAPI ...) stalled the event
    loop for tens of milliseconds, which made the p99 of /status ~100 ms under load. After
    start-up everything alive is moved to the permanent generation (``gc.freeze``), so later
    collections only walk what the service allocates, and the young generation is collected
    less often. Reference counting still frees almost everything at once; only cycles wait.
    """
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 50, 100)


def main_serve(config: str | Path, **overrides: Any) -> int:
    """``cellctl serve --config cell.toml``: the real cell."""
    settings = load_settings(config, **overrides)
    if settings.simulation:
        # simulation relaxes the token rules; a real cell must never run with it
        raise SettingsError(
            f"simulation = true in {config}: `cellctl serve` drives real hardware; "
            "use `cellctl sim` for the simulated cell"
        )
    configure_logging(settings.log_level)
    return serve(settings, hardware_from_settings(settings))


def main_sim(
    *,
    port: int = 8000,
    db: str | Path = DEFAULT_SIM_DB,
    seed: int = 0,
    time_scale: float = 1.0,
    host: str = "127.0.0.1",
    measurement: str = "point",
) -> int:
    """``cellctl sim``: the simulated cell (SimHardware in a thread) and the service connected
    to it through the real drivers, SQLite file ``db``, the sim tokens, open reads.
    ``measurement`` "sweep": the simulated head is first calibrated from rendered targets
    (:func:`~cellctl.service.sim_calibration.calibrate_sim_sensor`, ~10 s) and the cycle
    sweeps with the in-process camera."""
    from cellctl.service.sim_calibration import calibrate_sim_sensor, calibrate_sim_world
    from drivers.sim.hardware import SimHardware

    settings = sim_settings(host=host, port=port, db_url=str(db), measurement=measurement)
    configure_logging(settings.log_level)
    hw = SimHardware(seed=seed, time_scale=time_scale)
    hw.start_in_thread()
    try:
        calibration = calibrate_sim_world(hw.world, seed)
        sweep = settings.measurement == "sweep"
        sensor = calibrate_sim_sensor(hw.sensor, seed) if sweep else None
        real = hw.real_drivers()
        hardware = CellHardware(
            gantry=real.gantry,
            scara=real.scara,
            laser=real.laser,
            sim=hw,
            camera=hw.camera if sweep else None,
        )
        tokens = {t.role: t.token.get_secret_value() for t in settings.tokens}
        print(
            f"cellctl sim: world seed {seed}, time scale {time_scale:g}, database {db}\n"
            f"  calibration {calibration.name} (simulated golden sample)"
            + (", sensor from rendered targets" if sweep else "")
            + f"\n  measurement {settings.measurement}\n"
            f"  tokens: plc {tokens['plc']}  operator {tokens['operator']}  "
            f"engineer {tokens['engineer']}\n"
            "  reads are open; HMI at / , API docs at /docs",
            file=sys.stderr,
            flush=True,
        )
        return serve(settings, hardware, calibration=calibration, sensor=sensor)
    finally:
        hw.stop_in_thread()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m cellctl.service.runner sim|serve ...`` (until the cellctl CLI has them)."""
    import argparse

    from cellctl.service.cli import add_serve_parser, add_sim_parser

    parser = argparse.ArgumentParser(prog="cellctl")
    sub = parser.add_subparsers(dest="command", required=True)
    add_serve_parser(sub)
    add_sim_parser(sub)
    args = parser.parse_args(argv)
    code: int = args.handler(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
