"""Sensor calibration against the simulated head's true optics (``drivers.sim``).

Frames rendered by ``drivers.sim.targets`` with the true camera; the calibration must find the
``SensorTruth`` values within a few of its own reported standard deviations.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cellctl.calibration.calfile import load_calibration, save_calibration
from cellctl.errors import CalibrationError, CalibrationFileError
from cellctl.geometry.transforms import RigidTransform
from cellctl.vision.features import StripeScan
from cellctl.vision.sensor_calibration import (
    BoardSpec,
    HandEyeCalibration,
    IntrinsicsCalibration,
    LaserPlaneCalibration,
    SensorCalibration,
    calibrate_hand_eye,
    calibrate_intrinsics,
    calibrate_laser_plane,
    sensor_calibration_of,
    with_sensor_calibration,
)
from cellctl.vision.stripe import StripeResult, extract_stripe
from cellctl.vision.triangulation import CameraIntrinsics, LaserPlane, design_camera_pose
from drivers.sim.camera import SensorTruth
from drivers.sim.targets import (
    Chessboard,
    chessboard_views,
    laser_plane_camera,
    plate_poses,
    render_chessboard,
    render_plate_stripe,
    render_sphere_stripe,
)

SEED = 1
SPHERE_CENTRE = np.array([500.0, 600.0, 300.0])
SPHERE_RADIUS = 12.7


@dataclasses.dataclass
class Chain:
    sensor: SensorTruth
    board: BoardSpec
    intrinsics: IntrinsicsCalibration
    plate_views: list[tuple[np.ndarray, StripeResult]]
    laser: LaserPlaneCalibration
    sphere_scans: list[StripeScan]
    hand_eye: HandEyeCalibration


def _sphere_scans(
    sensor: SensorTruth,
    rng: np.random.Generator,
    offsets: Sequence[tuple[float, float, float, float]],
) -> list[StripeScan]:
    """Stripes on the reference sphere (cell frame, perfect gantry) at gantry poses that put
    the sensor origin at ``(dx, dy, dz)`` from the sphere top (sensor frame), R in deg."""
    scans = []
    for dx, dy, dz, r_deg in offsets:
        rz = Rotation.from_euler("z", r_deg, degrees=True)
        q = SPHERE_CENTRE - rz.apply([dx, dy, -SPHERE_RADIUS + dz])
        c_s = (
            (rz * sensor.mount.rotation)
            .inv()
            .apply(SPHERE_CENTRE - q - rz.apply(sensor.mount.translation_mm))
        )
        img, _ = render_sphere_stripe(sensor, c_s, SPHERE_RADIUS, rng)
        scans.append(StripeScan.from_stripe(extract_stripe(img), q, r_deg))
    return scans


_CAL_OFFSETS = [
    (dx, dy, 2.0, r)
    for dx in (-6.0, 0.0, 6.0)
    for dy in (-7.0, -3.0, 0.0, 3.0, 7.0)
    for r in (0.0, 90.0)
]


@pytest.fixture(scope="module")
def chain() -> Chain:
    sensor = SensorTruth.random(np.random.default_rng([SEED, 3]))
    b = Chessboard()
    spec = BoardSpec(b.inner, b.square_mm)
    rng = np.random.default_rng(SEED)
    frames = [render_chessboard(sensor, b, v, rng) for v in chessboard_views(sensor, b, rng, 15)]
    ic = calibrate_intrinsics(frames, spec)
    views: list[tuple[np.ndarray, StripeResult]] = []
    for pose in plate_poses(
        sensor,
        b,
        heights_mm=(-20.0, 0.0, 20.0),
        tilts_deg=((0.0, 0.0), (8.0, 0.0), (0.0, 8.0), (-8.0, -5.0)),
    ):
        board_img = render_chessboard(sensor, b, pose, rng)
        stripe_img, _, _ = render_plate_stripe(sensor, pose, rng)
        views.append((board_img, extract_stripe(stripe_img)))
    lc = calibrate_laser_plane(ic.intrinsics, views, spec)
    scans = _sphere_scans(sensor, rng, _CAL_OFFSETS)
    he = calibrate_hand_eye(
        ic.intrinsics,
        lc.plane,
        scans,
        sphere_centre_mm=SPHERE_CENTRE,
        sphere_radius_mm=SPHERE_RADIUS,
    )
    return Chain(sensor, spec, ic, views, lc, scans, he)


def _true_intrinsics(sensor: SensorTruth) -> CameraIntrinsics:
    return CameraIntrinsics(sensor.camera_matrix, sensor.dist_coeffs, 1280, 1024)


def _true_plane(sensor: SensorTruth) -> LaserPlane:
    n, d = laser_plane_camera(sensor)
    return LaserPlane(n, d)


def _true_mount_design(sensor: SensorTruth) -> RigidTransform:
    cam = RigidTransform(sensor.camera_rotation.as_matrix(), sensor.camera_translation_mm)
    mount = RigidTransform(sensor.mount.rotation.as_matrix(), sensor.mount.translation_mm)
    return mount.compose(cam.inverse()).compose(design_camera_pose())


def test_intrinsics_recovered_within_their_uncertainty(chain: Chain) -> None:
    ic, truth = chain.intrinsics, chain.sensor
    assert ic.n_views >= 12
    assert ic.rms_px < 0.15
    k = ic.intrinsics.camera_matrix
    est = np.array([k[0, 0], k[1, 1], k[0, 2], k[1, 2]])
    tk = truth.camera_matrix
    ref = np.array([tk[0, 0], tk[1, 1], tk[0, 2], tk[1, 2]])
    assert np.all(np.abs(est - ref) <= 4.0 * ic.std_camera_px), (est - ref, ic.std_camera_px)
    d_err = ic.intrinsics.dist_coeffs[:4] - truth.dist_coeffs[:4]
    assert np.all(np.abs(d_err) <= 4.0 * ic.std_dist[:4]), (d_err, ic.std_dist)
    assert ic.std_camera_px[0] < 3.0  # the views constrain the focal length to ~0.1 %


def test_laser_plane_recovered(chain: Chain) -> None:
    truth = _true_plane(chain.sensor)
    # with the true intrinsics the plane is within its reported uncertainty
    lc = calibrate_laser_plane(_true_intrinsics(chain.sensor), chain.plate_views, chain.board)
    angle = np.degrees(np.arccos(min(1.0, float(lc.plane.normal @ truth.normal))))
    assert angle <= 4.0 * float(np.linalg.norm(lc.normal_std_deg)), (angle, lc.normal_std_deg)
    assert abs(lc.plane.distance_mm - truth.distance_mm) <= 4.0 * lc.distance_std_mm
    assert lc.rms_mm < 0.02 and lc.n_poses == 12
    # the calibrated chain: within what the intrinsics' errors allow
    lc2 = chain.laser
    angle2 = np.degrees(np.arccos(min(1.0, float(lc2.plane.normal @ truth.normal))))
    assert angle2 < 0.05
    assert abs(lc2.plane.distance_mm - truth.distance_mm) < 0.1


def test_hand_eye_recovered(chain: Chain) -> None:
    s = chain.sensor
    he = calibrate_hand_eye(
        _true_intrinsics(s),
        _true_plane(s),
        chain.sphere_scans,
        sphere_centre_mm=SPHERE_CENTRE,
        sphere_radius_mm=SPHERE_RADIUS,
    )
    truth = _true_mount_design(s)
    rot_err = np.degrees(Rotation.from_matrix(he.mount.rotation @ truth.rotation.T).as_rotvec())
    t_err = he.mount.translation_mm - truth.translation_mm
    assert np.all(np.abs(rot_err) <= 4.0 * he.rotation_std_deg + 1e-4), (
        rot_err,
        he.rotation_std_deg,
    )
    assert np.all(np.abs(t_err) <= 4.0 * he.translation_std_mm + 1e-4), (
        t_err,
        he.translation_std_mm,
    )
    assert he.rms_mm < 0.02 and he.n_positions == len(_CAL_OFFSETS)


def test_calibrated_chain_measures_a_sphere_in_the_cell(chain: Chain) -> None:
    cal = SensorCalibration(chain.intrinsics, chain.laser, chain.hand_eye)
    model = cal.model()
    rng = np.random.default_rng(99)
    fresh = _sphere_scans(
        chain.sensor, rng, [(4.0, 5.0, -3.0, 45.0), (-5.0, -2.0, 4.0, 0.0), (1.0, -6.0, 0.0, 135.0)]
    )
    res = []
    for s in fresh:
        p = model.stripe_to_cell(np.where(s.valid, s.position_px, np.nan), s.readings_mm, s.r_deg)
        p = p[np.all(np.isfinite(p), axis=1)]
        assert p.shape[0] > 100
        res.append(np.linalg.norm(p - SPHERE_CENTRE, axis=1) - SPHERE_RADIUS)
    r = np.concatenate(res)
    assert np.sqrt(np.mean(r**2)) < 0.03 and abs(float(np.mean(r))) < 0.02


def test_json_round_trip_through_the_calibration_file(chain: Chain, tmp_path: Path) -> None:
    cal = SensorCalibration(chain.intrinsics, chain.laser, chain.hand_eye)
    base = load_calibration("paper-table3")
    path = tmp_path / "cell.json"
    assert sensor_calibration_of(base) is None
    save_calibration(with_sensor_calibration(base, cal), path)
    loaded = load_calibration(path)
    assert loaded.gantry == base.gantry  # the gantry parameters sit beside it, unchanged
    back = sensor_calibration_of(loaded)
    assert back is not None
    uv = np.array([[100.0, 500.0], [640.0, 512.0], [1200.0, 530.0]])
    np.testing.assert_allclose(
        back.model().pixels_to_sensor(uv), cal.model().pixels_to_sensor(uv), atol=1e-9
    )
    assert back.laser.rms_mm == cal.laser.rms_mm
    # a tampered sensor section fails the file's checksum
    text = path.read_text().replace('"n_poses": 12', '"n_poses": 13')
    path.write_text(text)
    with pytest.raises(CalibrationFileError, match="checksum"):
        load_calibration(path)


def test_malformed_sensor_section_is_named() -> None:
    with pytest.raises(CalibrationFileError, match="format"):
        SensorCalibration.from_json({"format": "other", "version": 1})
    with pytest.raises(CalibrationFileError, match="malformed"):
        SensorCalibration.from_json({"format": "cellctl-sensor", "version": 1, "camera": {}})


def test_too_little_data_is_a_calibration_error(chain: Chain) -> None:
    blank = [np.full((1024, 1280), 40, dtype=np.uint8)] * 5
    with pytest.raises(CalibrationError, match="found in 0 of 5"):
        calibrate_intrinsics(blank, chain.board)
    with pytest.raises(CalibrationError, match="usable plate pose"):
        calibrate_laser_plane(chain.intrinsics.intrinsics, chain.plate_views[:2], chain.board)
    with pytest.raises(CalibrationError, match="sphere position"):
        calibrate_hand_eye(
            chain.intrinsics.intrinsics,
            chain.laser.plane,
            chain.sphere_scans[:2],
            sphere_centre_mm=SPHERE_CENTRE,
            sphere_radius_mm=SPHERE_RADIUS,
        )
