"""The software's own time per cycle against SimHardware at real-time motion (time scale 1).

Slow (about 20 s per cycle of real motion): run with ``--run-slow``. The figures are printed
(``-s``) and docs/sequencer.md quotes them. Overhead = total - motion - sensor - processing
waits (the sequencer's and the drivers' own time); the issue's bound is 100 ms per cycle.
"""

from __future__ import annotations

import concurrent.futures
import json
from collections.abc import Iterator

import numpy as np
import pytest

from cellctl.calibration.calfile import Calibration
from cellctl.evaluation.program import PartProgram
from cellctl.sequencer import Sequencer
from drivers.sim.hardware import SimHardware
from tests.sequencer.conftest import SEED, Drivers

CYCLES = 3
OVERHEAD_LIMIT_S = 0.100


@pytest.fixture
def hw() -> Iterator[SimHardware]:
    with SimHardware(seed=SEED, time_scale=1.0) as sim:
        yield sim


@pytest.mark.slow
@pytest.mark.timeout(600)
async def test_overhead_per_cycle_at_time_scale_1(
    hw: SimHardware,
    drivers: Drivers,
    program: PartProgram,
    calibration: Calibration,
    pool: concurrent.futures.Executor,
) -> None:
    d = drivers
    seq = Sequencer(
        d.gantry, d.scara, d.laser, program=program, calibration=calibration, executor=pool
    )
    hw.set_time_scale(20.0)  # homing from the origin is not part of a cycle
    await seq.home()
    hw.set_time_scale(1.0)
    rows = []
    for i in range(CYCLES):
        hw.load_part(seed=100 + i)
        out = await seq.run_cycle(f"bench-{i}", f"part-{i}")
        assert out.state == "done", out.fault_text
        rows.append(out.timings)
        print(json.dumps({k: round(v, 4) for k, v in out.timings.items()}))
    overhead = np.array([r["overhead_s"] for r in rows])
    non_motion = np.array([r["non_motion_s"] for r in rows])
    print(
        f"overhead per cycle: mean {overhead.mean() * 1e3:.1f} ms, max {overhead.max() * 1e3:.1f}"
    )
    print(
        f"total - motion: mean {non_motion.mean() * 1e3:.1f} ms, max {non_motion.max() * 1e3:.1f}"
    )
    assert overhead.max() < OVERHEAD_LIMIT_S
    await seq.close()
