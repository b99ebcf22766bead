"""Parsers for ``cellctl serve`` and ``cellctl sim`` (registered in cellctl/cli.py COMMANDS)."""

from __future__ import annotations

import argparse
import sys

from cellctl.argtypes import int_at_least, positive_float

DEFAULT_SIM_DB = "cellctl-sim.sqlite"


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 0..65535, got {value}")
    return value


def check_startup_files(program: str, calibration: str | None, measurement: str) -> None:
    """Load the part program and the calibration the service is configured with, before
    anything else is touched (hardware links, the database: no file, migration or row is
    created), so that a bad file is refused with one line naming it instead of a failed
    start-up deep inside the server. Raises the loader's :class:`CellctlError`."""
    from cellctl.calibration.calfile import load_calibration
    from cellctl.evaluation.program import load_program
    from cellctl.service.settings import SettingsError

    load_program(program)
    cal = load_calibration(calibration) if calibration else None
    if measurement == "sweep":
        from cellctl.vision.sensor_calibration import sensor_calibration_of

        if cal is None or sensor_calibration_of(cal) is None:
            raise SettingsError(
                'measurement = "sweep" needs a sensor calibration: '
                + (
                    "no calibration is configured"
                    if cal is None
                    else f"calibration {calibration!r} has no 'sensor' section"
                )
            )


def _one_line(text: str) -> str:
    return " ".join(text.split())


def _cmd_serve(args: argparse.Namespace) -> int:
    from cellctl.errors import CellctlError
    from cellctl.service.runner import main_serve
    from cellctl.service.settings import load_settings

    overrides = {} if args.port is None else {"port": args.port}
    try:
        settings = load_settings(args.config, **overrides)
        check_startup_files(settings.program, settings.calibration, settings.measurement)
        return main_serve(args.config, **overrides)
    except CellctlError as exc:
        print(f"cellctl serve: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2


def _cmd_sim(args: argparse.Namespace) -> int:
    from cellctl.errors import CellctlError
    from cellctl.evaluation.program import load_program
    from cellctl.service.runner import main_sim
    from cellctl.service.settings import sim_settings

    try:
        # The simulation computes its own calibrations; the part program (CELLCTL_PROGRAM)
        # is checked before the simulated hardware and the database are touched.
        load_program(sim_settings(db_url=str(args.db)).program)
        return main_sim(
            port=args.port,
            db=args.db,
            seed=args.seed,
            time_scale=args.time_scale,
            measurement=args.measurement,
        )
    except CellctlError as exc:
        print(f"cellctl sim: error: {_one_line(str(exc))}", file=sys.stderr)
        return 2


def add_serve_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``cellctl serve --config cell.toml [--port N]``."""
    p = subparsers.add_parser(
        "serve",
        help="run the cell service on real hardware",
        description="Run the cell service (REST API, HMI, metrics) against the real gantry "
        "PLC, SCARA and laser head named in the config file. Settings: TOML file plus "
        "CELLCTL_* environment variables; unsafe settings are refused.",
    )
    p.add_argument("--config", required=True, metavar="cell.toml", help="settings file")
    p.add_argument("--port", type=_port, default=None, help="override the config's port")
    p.set_defaults(handler=_cmd_serve)


def add_sim_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """``cellctl sim [--port 8000] [--db PATH] [--seed N] [--time-scale F]
    [--measurement point|sweep]``."""
    p = subparsers.add_parser(
        "sim",
        help="run the cell service on simulated hardware (quick start)",
        description="Start the simulated cell hardware and the cell service connected to it "
        "through the real drivers, on an embedded SQLite file, bound to 127.0.0.1. Tokens "
        "sim-plc-token, sim-operator-token, sim-engineer-token; reads are open. The first "
        "stdout line is JSON with the URL.",
    )
    p.add_argument("--port", type=_port, default=8000, help="HTTP port (0: any free; default 8000)")
    p.add_argument(
        "--db",
        default=DEFAULT_SIM_DB,
        metavar="PATH",
        help=f"SQLite file (default {DEFAULT_SIM_DB})",
    )
    p.add_argument(
        "--seed",
        type=int_at_least(0, "seed "),
        default=0,
        metavar="N",
        help="world seed (default 0)",
    )
    p.add_argument(
        "--time-scale",
        type=positive_float("time scale "),
        default=1.0,
        metavar="F",
        help="simulated motion runs F times faster than real time (default 1)",
    )
    p.add_argument(
        "--measurement",
        choices=("point", "sweep"),
        default="point",
        help="point: the head's point readings; sweep: laser-stripe frames from the simulated "
        "camera, with the head calibrated from rendered targets at start (~10 s) "
        "(default point)",
    )
    p.set_defaults(handler=_cmd_sim)
