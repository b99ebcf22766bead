"""Synthetic end-to-end check against the virtual world's physical truth.

Per world (seeded): random gantry installation errors (drivers.sim, written independently of the
compensation code), the golden sample measured in several placements across the bed, a
calibration from those (calibrate_gantry), then many seeded parts with random deviations, load
scatter and sensor noise, each evaluated with the calibration (the program's default fit).

Truth: the true part points put through a least-squares best fit of P1..P4 onto design (scipy's
``Rotation.align_vectors``, not cellctl's Kabsch) and the lower-arm construction written out
here independently, i.e. the deviations an error-free measurement would report.

Claims checked, over 200 parts x 16 characteristics (P5/P6 z is exact by construction):
- the error of the reported deviation lies within 3 u (u = U / k) for >= 99 % of them and
  never beyond 5 u (Gaussian: 99.73 % within 3 u);
- the reported U covers the error for 90..99 % of them (nominal 95 % for k = 2).
Several worlds, because one world's calibration error is shared by all its parts.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from cellctl.calibration.calfile import Calibration, calibration_from_result
from cellctl.calibration.golden import Placement, calibrate_gantry
from cellctl.evaluation.evaluate import evaluate_part
from cellctl.evaluation.program import load_program
from drivers.sim.world import ARM_PLANE_Z_MM, DESIGN_POINTS_MM, Load, VirtualPart, World
from drivers.sim.world import Placement as WorldPlacement

WORLDS = 8
PARTS_PER_WORLD = 25
SENSOR_NOISE_MM = 0.01
FLANGES = ("P1", "P2", "P3", "P4")
ARMS = ("P5", "P6")
# Golden-sample placements on the bed: shift (mm) and turn about z (deg) from the fixture.
GOLDEN_PLACEMENTS = ((0, 0, 0), (250, 150, 8), (-250, -150, -8), (200, -200, 15), (-150, 250, -15))

FloatArray = NDArray[np.float64]


def _circle_plane_crossing(
    p1: FloatArray, p2: FloatArray, p3: FloatArray, z0: float, nominal: FloatArray
) -> FloatArray:
    """Circle through three points (centre from three linear equations) cut by z = z0, written
    as r (cos t u + sin t v) with rho cos(t - phi) = z0 - c_z; the crossing nearest nominal."""
    n = np.cross(p2 - p1, p3 - p1)
    n /= np.linalg.norm(n)
    a = np.array([n, p2 - p1, p3 - p1])
    b = np.array([n @ p1, (p2 @ p2 - p1 @ p1) / 2, (p3 @ p3 - p1 @ p1) / 2])
    c = np.linalg.solve(a, b)
    r = float(np.linalg.norm(p1 - c))
    u = (p1 - c) / r
    v = np.cross(n, u)
    phi = np.arctan2(r * v[2], r * u[2])
    delta = np.arccos((z0 - c[2]) / np.hypot(r * u[2], r * v[2]))
    candidates = [c + r * (np.cos(t) * u + np.sin(t) * v) for t in (phi + delta, phi - delta)]
    return min(candidates, key=lambda q: float(np.linalg.norm(q - nominal)))


def _true_deviations(part: VirtualPart) -> FloatArray:
    truth = part.true_points_part_mm()
    measured = np.array([truth[k] for k in FLANGES])
    design = np.array([DESIGN_POINTS_MM[k] for k in FLANGES])
    m_bar, d_bar = measured.mean(0), design.mean(0)
    rotation, _ = Rotation.align_vectors(design - d_bar, measured - m_bar)

    def to_design(p: FloatArray) -> FloatArray:
        return np.asarray(rotation.apply(p - m_bar) + d_bar)

    out = [to_design(truth[k]) - DESIGN_POINTS_MM[k] for k in FLANGES]
    for arm in ARMS:
        nominal = np.array(DESIGN_POINTS_MM[arm])
        p1, p2, p3 = (to_design(truth[f"{arm}.{i}"]) for i in (1, 2, 3))
        out.append(_circle_plane_crossing(p1, p2, p3, ARM_PLANE_Z_MM, nominal) - nominal)
    return np.array(out)


def _calibrate(world: World, rng: np.random.Generator) -> Calibration:
    nominal = WorldPlacement.nominal_fixture()
    placements = []
    for dx, dy, rz in GOLDEN_PLACEMENTS:
        where = WorldPlacement(
            Rotation.from_euler("z", rz, degrees=True) * nominal.rotation,
            nominal.translation_mm + np.array([dx, dy, 0.0]),
        )
        raw = world.raw_measurements(Load(world.golden, where), rng)
        placements.append(Placement.from_points(raw, world.golden.reference_mm()))
    result = calibrate_gantry(placements, sensor_noise_mm=SENSOR_NOISE_MM)
    assert result.rms_after_mm < 3 * SENSOR_NOISE_MM < result.rms_before_mm
    return calibration_from_result(result, f"world-{world.seed}", {"test": "synthetic"})


def test_compensated_deviations_match_the_truth_and_u_covers_the_error() -> None:
    program = load_program()
    mask = np.ones((6, 3), dtype=bool)
    mask[4:, 2] = False  # P5/P6 z: on the plane by construction
    z_scores = []
    uncompensated_errors = []
    for w in range(WORLDS):
        world = World(seed=100 + w, sensor_noise_mm=SENSOR_NOISE_MM)
        rng = np.random.default_rng([w, 5])
        calibration = _calibrate(world, rng)
        for k in range(PARTS_PER_WORLD):
            part = VirtualPart(seed=1000 * w + k)
            raw = world.raw_measurements(world.load(part, rng), rng)
            result = evaluate_part(raw, program, calibration)
            assert result.uncertainty is not None
            error = result.deviations_mm - _true_deviations(part)
            u = result.uncertainty.expanded_mm / result.uncertainty.coverage_factor
            assert np.all(u[mask] > 0)
            assert np.abs(error[~mask]).max() < 1e-9
            z_scores.append(error[mask] / u[mask])
            if k == 0:
                plain = evaluate_part(raw, program, None, monte_carlo=False)
                uncompensated_errors.append(
                    np.abs(plain.deviations_mm - _true_deviations(part)).max()
                )
    z = np.abs(np.array(z_scores))
    within_3u = float(np.mean(z <= 3.0))
    coverage = float(np.mean(z <= 2.0))
    per_characteristic = np.mean(z <= 2.0, axis=0)
    print(
        f"\n{z.shape[0]} parts x {z.shape[1]} characteristics: coverage of U (k=2) "
        f"{coverage:.4f}, within 3u {within_3u:.4f}, max |error|/u {z.max():.2f}; "
        f"per characteristic coverage {np.round(per_characteristic, 2).tolist()}; "
        f"uncompensated max error per world {np.round(uncompensated_errors, 3).tolist()} mm"
    )
    assert within_3u >= 0.99
    assert z.max() < 5.0
    assert 0.90 <= coverage <= 0.99
    # The installation errors matter: without compensation the same parts are far off.
    assert min(uncompensated_errors) > 10 * SENSOR_NOISE_MM
