"""The simulated cell's gantry calibration, computed once when ``cellctl sim`` starts.

Interpretation (documented in docs/rest-api.md): the real cell is calibrated with the golden
sample (issue 5's golden-sample cycle). ``cellctl sim`` needs an active calibration from the
start so that its results agree with ``/api/v1/sim/truth``; it takes the golden sample's readings
in several placements across the bed from the virtual world's raw-reading model (the same
physics the simulated laser head measures with, including its sensor noise) and runs the real
:func:`~cellctl.calibration.golden.calibrate_gantry` on them. Only simulation imports this.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cellctl.calibration.calfile import Calibration, calibration_from_result
from cellctl.calibration.golden import Placement, calibrate_gantry
from drivers.sim.world import Load, World
from drivers.sim.world import Placement as WorldPlacement

#: Golden-sample placements on the bed: shift x, y (mm) and turn about z (deg) from the fixture.
GOLDEN_PLACEMENTS: tuple[tuple[float, float, float], ...] = (
    (0, 0, 0),
    (250, 150, 8),
    (-250, -150, -8),
    (200, -200, 15),
    (-150, 250, -15),
)


def calibrate_sim_world(world: World, seed: int = 0) -> Calibration:
    """A gantry calibration of ``world`` from simulated golden-sample placements (seeded)."""
    rng = np.random.default_rng([seed, 77])
    nominal = WorldPlacement.nominal_fixture()
    placements = []
    for dx, dy, rz_deg in GOLDEN_PLACEMENTS:
        where = WorldPlacement(
            Rotation.from_euler("z", rz_deg, degrees=True) * nominal.rotation,
            nominal.translation_mm + np.array([dx, dy, 0.0]),
        )
        raw = world.raw_measurements(Load(world.golden, where), rng)
        placements.append(Placement.from_points(raw, world.golden.reference_mm()))
    result = calibrate_gantry(placements, sensor_noise_mm=max(world.sensor_noise_mm, 1e-3))
    return calibration_from_result(
        result, f"sim-world-{world.seed}", {"simulation": "golden sample, 5 placements"}
    )
