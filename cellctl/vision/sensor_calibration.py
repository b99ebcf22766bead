"""Calibration of the laser triangulation head: camera intrinsics, laser plane, hand-eye mount.

Frames and units as in :mod:`cellctl.vision.triangulation` (mm, deg at interfaces; pixels with
row r covering [r - 0.5, r + 0.5]).

1. **Intrinsics** (:func:`calibrate_intrinsics`): chessboard frames -> ``cv2.
   findChessboardCorners`` + ``cornerSubPix`` -> ``cv2.calibrateCameraExtended``. Reports the
   RMS reprojection error (px) and the standard deviations OpenCV estimates for fx, fy, cx, cy
   and the distortion terms. k3 is fixed at 0 by default: with the mild distortion of a
   long-focus head k3 is not separable from k1/k2 over the image and only adds variance.
2. **Laser plane** (:func:`calibrate_laser_plane`): a flat plate with a printed chessboard is
   put at several heights and tilts. At each pose one frame with ambient light (the board) and
   one with the laser (the stripe). The board's pose from ``cv2.solvePnP`` gives the plate's
   plane in the camera frame (chosen over known gantry heights: it needs neither the mount nor
   the gantry, so the three calibrations stay independent); the stripe's rays meet that plane
   in 3-D points of the laser sheet; a plane is fitted to all of them (SVD). Uncertainty: the
   larger of the residual-based and the leave-one-pose-out (jackknife) standard deviation, since
   each pose's PnP error moves all of its points together.
3. **Hand-eye mount** (:func:`calibrate_hand_eye`): a reference sphere of known radius and
   known centre (cell frame, e.g. a CMM-calibrated artifact ball) is crossed by stripes at
   several gantry positions (and R angles). Unknown: the mount ``R_m, t_m`` (sensor ->
   carriage). Every stripe point must lie on the sphere:
   ``|q + R_z(r) (R_m p_s + t_m) - c| = rho``; solved by ``scipy.optimize.least_squares``.
   (A sphere centre per position, as the brief suggested, is not observable from one stripe: a
   circle of points leaves the centre's side of the sheet open, so all points are fitted at
   once.) The residuals' RMS and the parameters' standard deviations come from the Jacobian.

The result :class:`SensorCalibration` serializes with ``to_json()`` / ``from_json()`` to the
``"sensor"`` section of the versioned calibration file (``cellctl.calibration.calfile`` keeps
unknown top-level sections under its checksum: ``Calibration(..., extra_sections={"sensor":
cal.to_json()})``; back: ``SensorCalibration.from_json(cal.extra_sections["sensor"])``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from cellctl.calibration.calfile import Calibration
from cellctl.errors import CalibrationError, CalibrationFileError
from cellctl.geometry.transforms import RigidTransform
from cellctl.vision.features import FeatureMeasurementError, StripeLike, StripeScan, fit_plane
from cellctl.vision.triangulation import (
    CameraIntrinsics,
    LaserPlane,
    SensorModel,
    design_camera_pose,
    intersect_rays_plane,
    stripe_pixels,
)

FloatArray = NDArray[np.float64]

SENSOR_FORMAT = "cellctl-sensor"
SENSOR_VERSION = 1
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
_MIN_VIEWS = 4
_OUTLIER_SIGMAS = 4.0


@dataclass(frozen=True)
class BoardSpec:
    """A chessboard: ``inner`` = (columns, rows) of inner corners, ``square_mm`` side."""

    inner: tuple[int, int] = (9, 7)
    square_mm: float = 6.0

    def object_points(self) -> NDArray[np.float32]:
        """Inner corners (N, 3) in the board frame (mm, z = 0), x fastest."""
        nx, ny = self.inner
        gx, gy = np.meshgrid(np.arange(nx), np.arange(ny))
        pts = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(nx * ny)]) * self.square_mm
        return pts.astype(np.float32)


def find_board(image: NDArray[np.generic], board: BoardSpec) -> NDArray[np.float32] | None:
    """Subpixel inner corners (N, 1, 2) px of ``board`` in an 8/16-bit grey frame, or None."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise CalibrationError(f"a board frame must be a 2-D grey image, got shape {img.shape}")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        raise CalibrationError(f"a board frame must be uint8 or uint16, got {img.dtype}")
    ok, corners = cv2.findChessboardCorners(
        img, board.inner, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not ok:
        return None
    refined = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
    return np.asarray(refined, dtype=np.float32)


# ------------------------------------------------------------------------------ intrinsics


@dataclass(frozen=True, eq=False)
class IntrinsicsCalibration:
    """Camera intrinsics with their quality. ``rms_px``: RMS reprojection error over all
    corners; ``std_camera_px``: standard deviations of (fx, fy, cx, cy); ``std_dist``: of the
    distortion terms (k1, k2, p1, p2, k3) (0 where fixed); ``n_views`` frames used,
    ``rejected_views`` indices of frames where the board was not found."""

    intrinsics: CameraIntrinsics
    rms_px: float
    std_camera_px: FloatArray
    std_dist: FloatArray
    per_view_rms_px: FloatArray
    n_views: int
    rejected_views: tuple[int, ...] = ()


def calibrate_intrinsics(
    frames: Sequence[NDArray[np.generic]],
    board: BoardSpec,
    *,
    fix_k3: bool = True,
) -> IntrinsicsCalibration:
    """Camera matrix and distortion from chessboard frames (see the module docstring)."""
    if not frames:
        raise CalibrationError("no chessboard frames given")
    h, w = np.asarray(frames[0]).shape[:2]
    obj, img, rejected = [], [], []
    for i, f in enumerate(frames):
        if np.asarray(f).shape[:2] != (h, w):
            raise CalibrationError(f"frame {i} is {np.asarray(f).shape}, the first {(h, w)}")
        c = find_board(f, board)
        if c is None:
            rejected.append(i)
            continue
        obj.append(board.object_points())
        img.append(c)
    if len(obj) < _MIN_VIEWS:
        raise CalibrationError(
            f"the board was found in {len(obj)} of {len(frames)} frames; need at least {_MIN_VIEWS}"
        )
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, k, d, _r, _t, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        obj, img, (int(w), int(h)), np.eye(3), np.zeros(5), flags=flags
    )
    std = np.asarray(std_in, dtype=np.float64).ravel()
    intr = CameraIntrinsics(
        np.asarray(k, dtype=np.float64), np.asarray(d, dtype=np.float64).ravel()[:5], int(w), int(h)
    )
    return IntrinsicsCalibration(
        intr,
        float(rms),
        std[:4],
        std[4:9],
        np.asarray(per_view, dtype=np.float64).ravel(),
        len(obj),
        tuple(rejected),
    )


# ------------------------------------------------------------------------------ laser plane


@dataclass(frozen=True, eq=False)
class LaserPlaneCalibration:
    """The laser sheet in the camera frame with its quality: ``rms_mm`` point residual,
    ``normal_std_deg`` tilt standard uncertainty (two in-plane axes), ``distance_std_mm`` of
    the plane's distance from the camera centre, ``n_points`` stripe points, ``n_poses`` plate
    poses used, ``rejected`` counts by reason."""

    plane: LaserPlane
    rms_mm: float
    normal_std_deg: FloatArray
    distance_std_mm: float
    n_points: int
    n_poses: int
    rejected: dict[str, int] = field(default_factory=dict)


def _plate_points(
    intr: CameraIntrinsics, board_img: NDArray[np.generic], stripe: StripeLike, board: BoardSpec
) -> FloatArray | None:
    corners = find_board(board_img, board)
    if corners is None:
        return None
    ok, rvec, tvec = cv2.solvePnP(
        board.object_points(),
        corners,
        intr.camera_matrix,
        intr.dist_coeffs,
        flags=cv2.SOLVEPNP_ITERATIVE,
    )
    if not ok:
        return None
    r = Rotation.from_rotvec(np.asarray(rvec, dtype=np.float64).ravel()).as_matrix()
    n = r[:, 2]
    plate = LaserPlane(n, float(n @ np.asarray(tvec, dtype=np.float64).ravel()))
    pos = np.where(np.asarray(stripe.valid, dtype=bool), np.asarray(stripe.position), np.nan)
    uv = stripe_pixels(
        pos, rows=bool(getattr(stripe, "rows", False)), index=getattr(stripe, "index", None)
    )
    pts = intersect_rays_plane(intr.rays(uv), plate)
    out: FloatArray = pts[np.all(np.isfinite(pts), axis=1)]
    return out


def calibrate_laser_plane(
    intrinsics: CameraIntrinsics,
    views: Sequence[tuple[NDArray[np.generic], StripeLike]],
    board: BoardSpec,
    *,
    min_points_per_pose: int = 50,
) -> LaserPlaneCalibration:
    """The laser sheet (camera frame) from plate poses: each view is (board frame, extracted
    stripe on the plate in the same pose). See the module docstring."""
    counts: dict[str, int] = {}
    groups: list[FloatArray] = []
    for img, stripe in views:
        pts = _plate_points(intrinsics, img, stripe, board)
        if pts is None:
            counts["board_not_found"] = counts.get("board_not_found", 0) + 1
            continue
        if pts.shape[0] < min_points_per_pose:
            counts["few_stripe_points"] = counts.get("few_stripe_points", 0) + 1
            continue
        groups.append(pts)
    if len(groups) < 3:
        raise CalibrationError(
            f"laser plane: {len(groups)} usable plate pose(s) of "
            f"{len(views)} (need 3, at different heights); rejected {counts}"
        )
    allp = np.vstack(groups)
    keep = np.ones(allp.shape[0], dtype=bool)
    try:
        for _ in range(3):
            pl = fit_plane(allp[keep])
            r = (allp - pl.centroid_mm) @ pl.normal
            mad = float(np.median(np.abs(r[keep])))
            new = np.abs(r) <= max(_OUTLIER_SIGMAS * 1.4826 * mad, 1e-3)
            if np.array_equal(new, keep):
                break
            keep = new
        pl = fit_plane(allp[keep])
    except FeatureMeasurementError as exc:
        raise CalibrationError(f"laser plane: {exc}") from exc
    if np.count_nonzero(~keep):
        counts["outlier_points"] = int(np.count_nonzero(~keep))
    # the plate heights must spread the points across the sheet, not along one line
    spread = np.linalg.svd(allp[keep] - allp[keep].mean(0), compute_uv=False)
    if spread[1] < 1e-3 * spread[0]:
        raise CalibrationError(
            "laser plane: the stripe points are nearly collinear; put the plate at several heights"
        )
    plane = LaserPlane(pl.normal, float(pl.normal @ pl.centroid_mm))
    # residual-based uncertainty
    tilt_std = np.sqrt(np.diag(pl.normal_cov))
    dist_std = pl.height_std_at(np.zeros(3))
    # jackknife over poses (each pose's board pose error is common to its points)
    if len(groups) >= 4:
        bounds = np.cumsum([0] + [g.shape[0] for g in groups])
        normals, dists = [], []
        for i in range(len(groups)):
            m = keep.copy()
            m[bounds[i] : bounds[i + 1]] = False
            pj = fit_plane(allp[m])
            nj = pj.normal if pj.normal @ plane.normal > 0 else -pj.normal
            normals.append(nj)
            dists.append(float(nj @ pj.centroid_mm))
        nn = np.array(normals)
        g = len(groups)
        jk_tilt = np.sqrt((g - 1) / g * np.sum(((nn - nn.mean(0)) @ pl.basis.T) ** 2, axis=0))
        jk_dist = float(np.sqrt((g - 1) / g * np.sum((np.array(dists) - np.mean(dists)) ** 2)))
        tilt_std = np.maximum(tilt_std, jk_tilt)
        dist_std = max(dist_std, jk_dist)
    return LaserPlaneCalibration(
        plane,
        pl.rms_mm,
        np.degrees(tilt_std),
        float(dist_std),
        int(np.count_nonzero(keep)),
        len(groups),
        counts,
    )


# ------------------------------------------------------------------------------ hand-eye


@dataclass(frozen=True, eq=False)
class HandEyeCalibration:
    """The mount (sensor -> carriage) with its quality: ``rms_mm`` of the sphere-distance
    residuals, ``rotation_std_deg`` (rotation-vector components), ``translation_std_mm``,
    ``n_points`` stripe points, ``n_positions`` gantry positions, ``rejected`` by reason."""

    mount: RigidTransform
    rms_mm: float
    rotation_std_deg: FloatArray
    translation_std_mm: FloatArray
    n_points: int
    n_positions: int
    rejected: dict[str, int] = field(default_factory=dict)


def calibrate_hand_eye(
    intrinsics: CameraIntrinsics,
    laser: LaserPlane,
    scans: Sequence[StripeScan],
    *,
    sphere_centre_mm: ArrayLike,
    sphere_radius_mm: float,
    camera_pose: RigidTransform | None = None,
) -> HandEyeCalibration:
    """The mount from stripes on a sphere of known centre (cell/readings frame, mm) and radius
    (mm) at several gantry poses (each :class:`StripeScan` carries its readings and R angle).
    ``camera_pose``: sensor -> camera, default :func:`design_camera_pose`."""
    cam = camera_pose or design_camera_pose()
    c = np.asarray(sphere_centre_mm, dtype=np.float64).reshape(3)
    rho = float(sphere_radius_mm)
    if not rho > 0:
        raise CalibrationError(f"sphere radius must be > 0 mm, got {sphere_radius_mm}")
    probe = SensorModel(intrinsics, laser, cam, RigidTransform.identity())
    ps, qs, rz = [], [], []
    counts: dict[str, int] = {}
    n_pos = 0
    for s in scans:
        pos = np.where(s.valid, s.position_px, np.nan)
        p = probe.stripe_to_sensor(pos, rows=s.rows, index=s.index)
        p = p[np.all(np.isfinite(p), axis=1)]
        if p.shape[0] < 20:
            counts["few_points_position"] = counts.get("few_points_position", 0) + 1
            continue
        n_pos += 1
        ps.append(p)
        qs.append(np.broadcast_to(s.readings_mm, p.shape))
        rz.append(
            np.broadcast_to(
                Rotation.from_euler("z", s.r_deg, degrees=True).as_matrix(), (p.shape[0], 3, 3)
            )
        )
    if n_pos < 3:
        raise CalibrationError(
            f"hand-eye: {n_pos} usable sphere position(s) (need 3); rejected {counts}"
        )
    p_all, q_all, r_all = np.vstack(ps), np.vstack(qs), np.concatenate(rz)

    def resid(x: FloatArray, p: FloatArray, q: FloatArray, r: FloatArray) -> FloatArray:
        pc = p @ Rotation.from_rotvec(x[:3]).as_matrix().T + x[3:]
        cell = q + np.einsum("nij,nj->ni", r, pc)
        out: FloatArray = np.linalg.norm(cell - c, axis=1) - rho
        return out

    keep = np.ones(p_all.shape[0], dtype=bool)
    x = np.zeros(6)
    for _ in range(3):
        sol = least_squares(
            resid,
            x,
            args=(p_all[keep], q_all[keep], r_all[keep]),
            method="lm",
            x_scale=np.array([1e-2] * 3 + [1.0] * 3),
        )
        x = sol.x
        r = resid(x, p_all, q_all, r_all)
        mad = float(np.median(np.abs(r[keep])))
        new = np.abs(r) <= max(_OUTLIER_SIGMAS * 1.4826 * mad, 1e-3)
        if np.array_equal(new, keep):
            break
        keep = new
    r = resid(x, p_all[keep], q_all[keep], r_all[keep])
    dof = max(int(np.count_nonzero(keep)) - 6, 1)
    var = float(r @ r) / dof
    jac = sol.jac
    try:
        cov = var * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError as exc:
        raise CalibrationError(
            "hand-eye: the sphere positions do not determine the mount; "
            "vary the stripe's position on the sphere"
        ) from exc
    if np.count_nonzero(~keep):
        counts["outlier_points"] = int(np.count_nonzero(~keep))
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    mount = RigidTransform(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:])
    return HandEyeCalibration(
        mount,
        float(np.sqrt(np.mean(r**2))),
        np.degrees(std[:3]),
        std[3:],
        int(np.count_nonzero(keep)),
        n_pos,
        counts,
    )


# ------------------------------------------------------------------------------ the result


@dataclass(frozen=True, eq=False)
class SensorCalibration:
    """The head's full calibration: intrinsics, laser plane, mount, and the design camera pose
    that defines the sensor frame (``standoff_mm``, ``baseline_mm``)."""

    intrinsics: IntrinsicsCalibration
    laser: LaserPlaneCalibration
    hand_eye: HandEyeCalibration
    standoff_mm: float = 200.0
    baseline_mm: float = 100.0

    def model(self) -> SensorModel:
        """The :class:`SensorModel` for triangulation."""
        return SensorModel(
            self.intrinsics.intrinsics,
            self.laser.plane,
            design_camera_pose(self.standoff_mm, self.baseline_mm),
            self.hand_eye.mount,
        )

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON ``"sensor"`` section (mm, deg, px)."""
        ic, lc, he = self.intrinsics, self.laser, self.hand_eye
        return {
            "format": SENSOR_FORMAT,
            "version": SENSOR_VERSION,
            "design": {"standoff_mm": self.standoff_mm, "baseline_mm": self.baseline_mm},
            "camera": {
                "width": ic.intrinsics.width,
                "height": ic.intrinsics.height,
                "camera_matrix": ic.intrinsics.camera_matrix.tolist(),
                "dist_coeffs": ic.intrinsics.dist_coeffs.tolist(),
                "rms_px": ic.rms_px,
                "std_camera_px": ic.std_camera_px.tolist(),
                "std_dist": ic.std_dist.tolist(),
                "per_view_rms_px": ic.per_view_rms_px.tolist(),
                "n_views": ic.n_views,
                "rejected_views": list(ic.rejected_views),
            },
            "laser_plane": {
                "normal": lc.plane.normal.tolist(),
                "distance_mm": lc.plane.distance_mm,
                "rms_mm": lc.rms_mm,
                "normal_std_deg": lc.normal_std_deg.tolist(),
                "distance_std_mm": lc.distance_std_mm,
                "n_points": lc.n_points,
                "n_poses": lc.n_poses,
                "rejected": dict(lc.rejected),
            },
            "mount": {
                "rotvec_deg": np.degrees(he.mount.as_rotvec()).tolist(),
                "translation_mm": he.mount.translation_mm.tolist(),
                "rms_mm": he.rms_mm,
                "rotation_std_deg": he.rotation_std_deg.tolist(),
                "translation_std_mm": he.translation_std_mm.tolist(),
                "n_points": he.n_points,
                "n_positions": he.n_positions,
                "rejected": dict(he.rejected),
            },
        }

    @classmethod
    def from_json(cls, doc: Mapping[str, Any]) -> SensorCalibration:
        """Inverse of :meth:`to_json`; raises :class:`CalibrationFileError` naming the bad or
        missing entry."""
        try:
            if doc.get("format") != SENSOR_FORMAT or doc.get("version") != SENSOR_VERSION:
                raise CalibrationFileError(
                    f"sensor section: expected format {SENSOR_FORMAT!r} version "
                    f"{SENSOR_VERSION}, got {doc.get('format')!r} {doc.get('version')!r}"
                )
            c, lp, m = doc["camera"], doc["laser_plane"], doc["mount"]
            intr = CameraIntrinsics(
                np.array(c["camera_matrix"], dtype=float),
                np.array(c["dist_coeffs"], dtype=float),
                int(c["width"]),
                int(c["height"]),
            )
            ic = IntrinsicsCalibration(
                intr,
                float(c["rms_px"]),
                np.array(c["std_camera_px"]),
                np.array(c["std_dist"]),
                np.array(c["per_view_rms_px"]),
                int(c["n_views"]),
                tuple(c["rejected_views"]),
            )
            lc = LaserPlaneCalibration(
                LaserPlane(np.array(lp["normal"], dtype=float), float(lp["distance_mm"])),
                float(lp["rms_mm"]),
                np.array(lp["normal_std_deg"]),
                float(lp["distance_std_mm"]),
                int(lp["n_points"]),
                int(lp["n_poses"]),
                dict(lp["rejected"]),
            )
            mount = RigidTransform.from_rotvec(
                np.radians(np.array(m["rotvec_deg"], float)),
                np.array(m["translation_mm"], dtype=float),
            )
            he = HandEyeCalibration(
                mount,
                float(m["rms_mm"]),
                np.array(m["rotation_std_deg"]),
                np.array(m["translation_std_mm"]),
                int(m["n_points"]),
                int(m["n_positions"]),
                dict(m["rejected"]),
            )
            d = doc["design"]
            return cls(ic, lc, he, float(d["standoff_mm"]), float(d["baseline_mm"]))
        except CalibrationFileError:
            raise
        except (KeyError, TypeError, ValueError, CalibrationError) as exc:
            raise CalibrationFileError(f"sensor section is malformed: {exc!r}") from exc


SENSOR_SECTION = "sensor"
"""Name of the top-level section of the versioned calibration file that holds the sensor
calibration, next to the gantry parameters (carried inside the file's checksum)."""


def with_sensor_calibration(calibration: Calibration, sensor: SensorCalibration) -> Calibration:
    """``calibration`` with its ``"sensor"`` section set to ``sensor`` (other sections kept);
    save it with :func:`cellctl.calibration.calfile.save_calibration`."""
    sections = dict(calibration.extra_sections)
    sections[SENSOR_SECTION] = sensor.to_json()
    return dataclasses.replace(calibration, extra_sections=sections)


def sensor_calibration_of(calibration: Calibration) -> SensorCalibration | None:
    """The sensor calibration stored in a calibration file, or None if it has none."""
    section = calibration.extra_sections.get(SENSOR_SECTION)
    return None if section is None else SensorCalibration.from_json(section)
