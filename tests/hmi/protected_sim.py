"""``cellctl sim`` with PROTECTED reads, for the HMI's login-first path:
``python -m tests.hmi.protected_sim --port 0 --db PATH [--seed N] [--time-scale F]``.

``cellctl sim`` always opens reads, so this launcher builds the same simulated cell the way
:func:`cellctl.service.runner.main_sim` does (SimHardware in a thread, the world calibrated
from the simulated golden sample, the real drivers, the sim tokens) with ``open_reads =
false``: every read then needs a token, as on a real cell configured that way."""

from __future__ import annotations

import argparse
import sys

from cellctl.service.app import CellHardware
from cellctl.service.runner import configure_logging, serve
from cellctl.service.settings import sim_settings
from cellctl.service.sim_calibration import calibrate_sim_world
from drivers.sim.hardware import SimHardware


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="protected_sim", description=__doc__)
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--db", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--time-scale", type=float, default=1.0)
    args = parser.parse_args(argv)
    settings = sim_settings(host="127.0.0.1", port=args.port, db_url=args.db, open_reads=False)
    configure_logging(settings.log_level)
    hw = SimHardware(seed=args.seed, time_scale=args.time_scale)
    hw.start_in_thread()
    try:
        calibration = calibrate_sim_world(hw.world, args.seed)
        real = hw.real_drivers()
        hardware = CellHardware(gantry=real.gantry, scara=real.scara, laser=real.laser, sim=hw)
        return serve(settings, hardware, calibration=calibration)
    finally:
        hw.stop_in_thread()


if __name__ == "__main__":
    sys.exit(main())
