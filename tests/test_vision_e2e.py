"""End to end in simulation: rendered stripe frames -> extraction -> triangulation -> features,
compared with the virtual world's truth points (cell frame, mm).

The gantry is perfect (``InstallationErrors.none()``) so that readings are true cell
coordinates and the comparison isolates the vision chain; the head is a random as-built one
(``SensorTruth.random``) with the model a perfect calibration would give (the calibration
itself is tested in ``tests/unit/test_sensor_calibration.py``). Sweep poses are planned from
the *nominal* feature positions (design points through the nominal fixture), not the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

from cellctl.vision.features import (
    FeatureMeasurementError,
    FeatureResult,
    StripeScan,
    flange_sweep,
    measure_flange,
    measure_pad,
    pad_sweep,
)
from cellctl.vision.stripe import extract_stripe
from cellctl.vision.triangulation import SensorModel
from drivers.base import GantryPosition
from drivers.sim.camera import SensorTruth, SimCamera, StripeRenderer
from drivers.sim.faults import FaultInjector
from drivers.sim.gantry_truth import InstallationErrors
from drivers.sim.world import DESIGN_POINTS_MM, FLANGE_IDS, Load, Placement, World
from tests.unit.test_triangulation import model_from_truth


def _nominal(feature: str, world: World, load: Load, arm_pose: int = 0) -> np.ndarray:
    if feature in FLANGE_IDS:
        return Placement.nominal_fixture().apply(np.array(DESIGN_POINTS_MM[feature]))
    # arm pads: the nominal pose point is not in Table 1; plan from the truth rounded to 1 mm
    # plus a seeded 1 mm planning offset (the sweep must not need the exact answer)
    truth = world.true_points_cell_mm(load)[f"{feature}.{arm_pose}"]
    return np.round(truth) + np.random.default_rng(world.seed).normal(0.0, 1.0, 3)


def _scans(
    renderer: StripeRenderer, load: Load, poses: list[tuple[np.ndarray, float]], arm_pose: int = 1
) -> list[StripeScan]:
    out = []
    for q, r_deg in poses:
        res = renderer.render(
            GantryPosition(q[0], q[0], q[1], q[2], r_deg), load, arm_pose=arm_pose
        )
        out.append(StripeScan.from_stripe(extract_stripe(res.image), q, r_deg))
    return out


def _setup(seed: int) -> tuple[World, Load, StripeRenderer, SensorModel]:
    world = World(seed=seed, installation_errors=InstallationErrors.none())
    sensor = SensorTruth.random(np.random.default_rng([seed, 3]))
    return (
        world,
        world.load(world.part),
        StripeRenderer(world, sensor, seed=seed),
        model_from_truth(sensor),
    )


def _flange(seed: int, feature: str) -> tuple[FeatureResult, np.ndarray]:
    world, load, renderer, model = _setup(seed)
    nominal = _nominal(feature, world, load)
    res = measure_flange(
        _scans(renderer, load, flange_sweep(nominal)), model, feature=feature, nominal_mm=nominal
    )
    return res, world.true_points_cell_mm(load)[feature]


def _pad(seed: int, arm: str, pose: int) -> tuple[FeatureResult, np.ndarray]:
    world, load, renderer, model = _setup(seed)
    nominal = _nominal(arm, world, load, pose)
    res = measure_pad(
        _scans(renderer, load, pad_sweep(nominal), pose), model, feature=f"{arm}.{pose}"
    )
    return res, world.true_points_cell_mm(load)[f"{arm}.{pose}"]


def _coverage(
    results: list[tuple[FeatureResult, np.ndarray]],
) -> tuple[float, np.ndarray, np.ndarray]:
    err = np.array([r.centre_mm - t for r, t in results])
    u = np.array([r.std_mm for r, _ in results])
    z = err / u
    return float(np.mean(np.abs(z) <= 3.0)), err, z


def _check(
    results: list[tuple[FeatureResult, np.ndarray]], max_err_mm: float, min_spread: float
) -> None:
    cov, err, z = _coverage(results)
    print(
        f"\n{len(results)} features: coverage |e| <= 3u {cov:.3f}, RMS error (x, y, z) "
        f"{np.sqrt(np.mean(err**2, axis=0))} mm, RMS e/u {np.sqrt(np.mean(z**2, axis=0))}"
    )
    assert cov >= 0.97, (cov, err, z)
    assert np.abs(err).max() < max_err_mm
    # the uncertainties are not inflated to pass: the normalized errors have real spread in
    # the plane (z along the normal is where the plane pins the centre)
    assert np.sqrt(np.mean(z[:, :2] ** 2)) > min_spread


def test_flange_centres_match_the_truth_within_their_uncertainty() -> None:
    results = [_flange(seed, FLANGE_IDS[seed % 4]) for seed in range(24)]
    _check(results, 0.05, 0.5)
    for r, _ in results:
        assert r.n_edge_points >= 20 and r.n_points > 5000
        assert "invalid_column" in r.rejected  # the hole and the background are counted
        # the world's hole radius (apparent: a little larger, see docs/vision.md)
        assert r.radius_mm is not None and abs(r.radius_mm - 10.0) < 0.3


def test_arm_pad_centres_match_the_truth_within_their_uncertainty() -> None:
    results = [_pad(seed, ("P5", "P6")[seed % 2], seed % 3 + 1) for seed in range(6)]
    # the pad's uncertainty is conservative (~2x, see docs/vision.md): the run ends' column
    # quantization is counted as shared by all parallel stripes
    _check(results, 0.06, 0.12)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_flange_and_pad_centres_many_seeds() -> None:
    flanges = [_flange(seed, k) for seed in range(100, 140) for k in FLANGE_IDS]
    _check(flanges, 0.05, 0.5)
    pads = [
        _pad(seed, arm, pose)
        for seed in range(100, 110)
        for arm in ("P5", "P6")
        for pose in (1, 2, 3)
    ]
    _check(pads, 0.06, 0.12)


async def test_no_stripe_fault_is_a_measurement_error() -> None:
    world = World(seed=5, installation_errors=InstallationErrors.none())
    faults = FaultInjector()
    cam = SimCamera(world, faults=faults, seed=5)
    model = model_from_truth(cam.sensor)
    nominal = _nominal("P1", world, cam.load)
    await cam.connect()
    try:
        faults.inject("no_stripe")
        scans = []
        for q, r_deg in flange_sweep(nominal):
            frame = await cam.grab(GantryPosition(q[0], q[0], q[1], q[2], r_deg))
            scans.append(StripeScan.from_stripe(extract_stripe(frame.image), q, r_deg))
    finally:
        await cam.close()
    with pytest.raises(FeatureMeasurementError, match="too few valid stripe points"):
        measure_flange(scans, model, feature="P1", nominal_mm=nominal)
    with pytest.raises(FeatureMeasurementError):
        measure_pad(scans, model, feature="P5.1")


def test_a_sweep_that_misses_the_hole_is_a_measurement_error() -> None:
    world, load, renderer, model = _setup(6)
    nominal = _nominal("P2", world, load)
    # all stripes on one side of the hole centre: the edge covers less than half the circle
    poses = [(q + np.array([0.0, 6.0, 0.0]), r) for q, r in flange_sweep(nominal, half_span_mm=3.0)]
    with pytest.raises(FeatureMeasurementError, match=r"half the circle|hole shows"):
        measure_flange(_scans(renderer, load, poses), model, feature="P2", nominal_mm=nominal)
    far = [(q + np.array([0.0, 20.0, 0.0]), r) for q, r in flange_sweep(nominal)]
    with pytest.raises(FeatureMeasurementError, match="hole shows in 0"):
        measure_flange(_scans(renderer, load, far), model, feature="P2", nominal_mm=nominal)
