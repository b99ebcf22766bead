"""Triangulation: pixels -> camera/sensor/cell points, checked against the simulator's truth.

The expected values come from ``drivers.sim`` (true optics, true 3-D stripe points), never from
the code under test. ``model_from_truth`` builds the model a perfect calibration would give.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from cellctl.errors import CalibrationError, GeometryError
from cellctl.geometry.transforms import RigidTransform
from cellctl.vision.stripe import extract_stripe
from cellctl.vision.triangulation import (
    CameraIntrinsics,
    LaserPlane,
    SensorModel,
    design_camera_pose,
    intersect_rays_plane,
    stripe_pixels,
)
from drivers.base import GantryPosition
from drivers.sim.camera import SensorTruth, StripeRenderer
from drivers.sim.gantry_truth import InstallationErrors
from drivers.sim.targets import BoardPose, laser_plane_camera, render_plate_stripe
from drivers.sim.world import DESIGN_POINTS_MM, Placement, World


def model_from_truth(sensor: SensorTruth, width: int = 1280, height: int = 1024) -> SensorModel:
    """The model of a perfect calibration: true intrinsics and laser plane, and the mount
    that makes the composite camera -> carriage transform the true one with the design
    camera pose."""
    intr = CameraIntrinsics(sensor.camera_matrix, sensor.dist_coeffs, width, height)
    n, d = laser_plane_camera(sensor)
    cam_true = RigidTransform(sensor.camera_rotation.as_matrix(), sensor.camera_translation_mm)
    mount_true = RigidTransform(sensor.mount.rotation.as_matrix(), sensor.mount.translation_mm)
    design = design_camera_pose()
    return SensorModel(
        intr, LaserPlane(n, d), design, mount_true.compose(cam_true.inverse()).compose(design)
    )


def _sheet_points(sensor: SensorTruth, rng: np.random.Generator, n: int) -> np.ndarray:
    p = np.column_stack([rng.uniform(-45, 45, n), np.zeros(n), rng.uniform(-25, 25, n)])
    nrm = sensor.laser_normal
    return p - ((p - sensor.laser_point_mm) @ nrm)[:, None] * nrm


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000))
def test_pixels_back_to_sensor_points_exactly(seed: int) -> None:
    sensor = SensorTruth.random(np.random.default_rng(seed))
    model = model_from_truth(sensor)
    pts = _sheet_points(sensor, np.random.default_rng(seed + 1), 200)
    uv = sensor.project(pts)
    cam = model.pixels_to_camera(uv)
    np.testing.assert_allclose(cam, sensor.to_camera(pts), atol=1e-8)
    # the sensor frame differs from the truth's by the camera pointing error; the composite
    # camera -> carriage must agree
    true_carriage = sensor.mount.apply(pts)
    np.testing.assert_allclose(
        model.sensor_to_cell(model.camera_to_sensor(cam), np.zeros(3)), true_carriage, atol=1e-8
    )


def test_invalid_positions_stay_nan_and_index_maps_columns() -> None:
    sensor = SensorTruth.nominal()
    model = model_from_truth(sensor)
    pos = np.array([500.0, np.nan, 520.0])
    p = model.stripe_to_sensor(pos, index=np.array([10, 11, 900]))
    assert np.all(np.isnan(p[1])) and np.all(np.isfinite(p[[0, 2]]))
    # column 900 lies right of column 10: +x_s
    assert p[2, 0] > p[0, 0] + 50
    uv = stripe_pixels(pos, rows=True, index=np.array([3, 4, 5]))
    np.testing.assert_array_equal(uv[0], [500.0, 3.0])
    with pytest.raises(GeometryError, match="index has 2 entries"):
        stripe_pixels(pos, index=np.array([1, 2]))


def test_bad_models_are_refused() -> None:
    with pytest.raises(CalibrationError, match="normal"):
        LaserPlane(np.zeros(3), 1.0)
    with pytest.raises(CalibrationError, match="camera_matrix"):
        CameraIntrinsics(np.zeros((3, 3)), np.zeros(5), 10, 10)
    with pytest.raises(CalibrationError, match="dist_coeffs"):
        CameraIntrinsics(np.eye(3), np.zeros(3), 10, 10)
    with pytest.raises(GeometryError):
        design_camera_pose(0.0, 100.0)
    # a ray parallel to the plane or behind the camera has no intersection
    pl = LaserPlane(np.array([0.0, 0.0, 1.0]), 100.0)
    p = intersect_rays_plane(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]), pl)
    assert np.isnan(p[:2]).all() and np.allclose(p[2], [0, 0, 100])


def test_design_pose_matches_the_nominal_head() -> None:
    sensor = SensorTruth.nominal()
    np.testing.assert_allclose(
        design_camera_pose().rotation, sensor.camera_rotation.as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        design_camera_pose().translation_mm, sensor.camera_translation_mm, atol=1e-9
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rendered_flat_plate_triangulates_to_its_truth(seed: int) -> None:
    sensor = SensorTruth.random(np.random.default_rng([seed, 3]))
    model = model_from_truth(sensor)
    rng = np.random.default_rng(seed)
    errs = []
    for tilt, h in (((0.0, 0.0), 0.0), ((6.0, -4.0), 15.0), ((-5.0, 3.0), -15.0)):
        r_ps = Rotation.from_euler("xy", tilt, degrees=True)
        origin_s = np.array([0.0, 0.0, h])
        pose = BoardPose(sensor.camera_rotation * r_ps, sensor.to_camera(origin_s)[0])
        img, centre, truth = render_plate_stripe(sensor, pose, rng)
        s = extract_stripe(img)
        carriage = model.stripe_to_cell(np.where(s.valid, s.position, np.nan), np.zeros(3))
        ok = s.valid & np.isfinite(truth[:, 0])
        assert np.count_nonzero(ok) > 0.8 * np.count_nonzero(np.isfinite(centre))
        # truth is in the camera frame: map to the carriage frame with the true transforms
        truth_s = sensor.camera_rotation.inv().apply(truth[ok] - sensor.camera_translation_mm)
        errs.append(carriage[ok] - sensor.mount.apply(truth_s))
    e = np.vstack(errs)
    rms = np.sqrt(np.mean(np.sum(e**2, axis=1)))
    # 0.05 px of stripe noise is ~0.01 mm of height here
    assert rms < 0.02, rms
    assert np.abs(e.mean(axis=0)).max() < 0.005


@pytest.mark.parametrize("r_deg", [0.0, 30.0])
def test_stripe_to_cell_matches_the_worlds_points(r_deg: float) -> None:
    world = World(seed=4, installation_errors=InstallationErrors.none())
    sensor = SensorTruth.random(np.random.default_rng([4, 3]))
    renderer = StripeRenderer(world, sensor, seed=4)
    load = world.load(world.part)
    nominal = Placement.nominal_fixture().apply(np.array(DESIGN_POINTS_MM["P2"]))
    q = nominal + np.array([0.0, 14.0, 0.0])  # clear of the hole: a full flange stripe
    res = renderer.render(GantryPosition(q[0], q[0], q[1], q[2], r_deg), load)
    s = extract_stripe(res.image)
    pts = model_from_truth(sensor).stripe_to_cell(np.where(s.valid, s.position, np.nan), q, r_deg)
    ok = s.valid & np.isfinite(res.points_cell_mm[:, 0])
    assert np.count_nonzero(ok) > 500
    e = pts[ok] - res.points_cell_mm[ok]
    assert np.sqrt(np.mean(np.sum(e**2, axis=1))) < 0.02
