"""Laser triangulation: stripe pixels -> 3-D points in the camera, sensor and cell frames.

Frames (all lengths mm, angles deg at interfaces, rad inside)
--------------------------------------------------------------
- **image**: pixel coordinates ``(u, v)`` = (column, row); pixel centre convention, row ``r``
  covers ``[r - 0.5, r + 0.5]`` (the same convention as ``cellctl.vision.stripe``).
- **camera**: OpenCV's pinhole frame (origin at the projection centre, z forward along the
  optical axis, x right, y down). The laser sheet is the plane ``n_c . p_c = d_c`` here.
- **sensor**: the laser head's design frame. Origin at the head's reference (stand-off) point,
  the point measured when the axes read that point's nominal coordinates; z up (towards the
  emitter), the laser sheet nominally ``y_s = 0`` with the stripe along ``x_s``; the camera sits
  ``baseline_mm`` off in ``-y_s`` at the emitter height ``standoff_mm`` and looks at the origin.
  ``p_cam = R_cs p_s + t_cs`` (:func:`design_camera_pose` gives the design ``R_cs, t_cs``; an
  as-built camera pointing error is absorbed by the hand-eye mount, see below).
- **carriage**: origin at the gantry's tool point for the current axis readings, axes parallel
  to the cell axes at R = 0, turned by the R axis about z. ``p_carriage = R_m p_s + t_m`` (the
  *mount*, found by the hand-eye calibration; nominally identity).
- **cell (readings)**: the gantry's nominal cell coordinates, i.e. the frame of the axis
  readings: ``p_cell = (x, y, z)_readings + R_z(r_deg) (R_m p_s + t_m)``. These are "raw"
  coordinates like the rows of the raw-measurement CSV; the gantry compensation model
  (``cellctl.geometry.gantry_model``) maps them to the true cell frame. For a perfect gantry
  (and in the simulator with ``InstallationErrors.none()``) they are the true cell coordinates.

Everything is vectorized over points; invalid stripe columns (NaN) stay NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from cellctl.errors import CalibrationError, GeometryError
from cellctl.geometry.transforms import RigidTransform
from cellctl.vision.stripe import FrameError

FloatArray = NDArray[np.float64]

# A ray meeting the laser sheet at a grazing angle below this (|n . ray|) has no useful
# intersection: the depth would be dominated by noise.
_MIN_RAY_PLANE_COS = 1e-6


@dataclass(frozen=True, eq=False)
class CameraIntrinsics:
    """Pinhole camera with OpenCV's distortion model.

    ``camera_matrix`` 3x3 (px), ``dist_coeffs`` (k1, k2, p1, p2[, k3 ...]) dimensionless,
    ``width``/``height`` of the image (px).
    """

    camera_matrix: FloatArray
    dist_coeffs: FloatArray
    width: int
    height: int

    def __post_init__(self) -> None:
        k = np.asarray(self.camera_matrix, dtype=np.float64)
        d = np.asarray(self.dist_coeffs, dtype=np.float64).ravel()
        if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise CalibrationError(
                f"camera_matrix must be a finite 3x3 matrix with positive "
                f"focal lengths, got {k.tolist()}"
            )
        if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
            raise CalibrationError(
                f"dist_coeffs must hold 4, 5, 8, 12 or 14 finite OpenCV "
                f"coefficients, got {d.tolist()}"
            )
        if self.width < 1 or self.height < 1:
            raise CalibrationError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "camera_matrix", k)
        object.__setattr__(self, "dist_coeffs", d)

    def normalized(self, uv_px: ArrayLike) -> FloatArray:
        """Undistorted normalized image coordinates (x/z, y/z) of pixels ``uv_px`` (N, 2).

        NaN rows stay NaN (they are not passed to OpenCV)."""
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
        out = np.full(uv.shape, np.nan)
        ok = np.all(np.isfinite(uv), axis=1)
        if np.any(ok):
            pts = np.ascontiguousarray(uv[ok].reshape(-1, 1, 2))
            # Iterative undistortion to convergence: the default 5 iterations leave ~1e-3 px
            # at the corners for k1 ~ -0.1.
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
            und = cv2.undistortPoints(
                pts, self.camera_matrix, self.dist_coeffs, None, None, None, crit
            )
            out[ok] = und.reshape(-1, 2)
        return out

    def rays(self, uv_px: ArrayLike) -> FloatArray:
        """Camera-frame ray directions ``(x, y, 1)`` (not unit) through pixels (N, 2)."""
        xy = self.normalized(uv_px)
        return np.column_stack([xy, np.where(np.isfinite(xy[:, 0]), 1.0, np.nan)])

    def project(self, points_camera_mm: ArrayLike) -> FloatArray:
        """Pixels (N, 2) of camera-frame points (N, 3), with distortion."""
        p = np.ascontiguousarray(np.asarray(points_camera_mm, dtype=np.float64).reshape(-1, 1, 3))
        uv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), self.camera_matrix, self.dist_coeffs)
        return np.asarray(uv, dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True, eq=False)
class LaserPlane:
    """The laser sheet in the camera frame: ``normal . p = distance_mm`` (unit normal).

    The sign is normalized so that ``distance_mm >= 0``."""

    normal: FloatArray
    distance_mm: float

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=np.float64).ravel()
        norm = float(np.linalg.norm(n)) if n.shape == (3,) else 0.0
        if not np.isfinite(norm) or norm < 1e-12 or not np.isfinite(self.distance_mm):
            raise CalibrationError(
                f"laser plane needs a finite non-zero normal and a finite "
                f"distance, got {self.normal!r}, {self.distance_mm!r}"
            )
        d = float(self.distance_mm) / norm
        n = n / norm
        if d < 0:
            n, d = -n, -d
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "distance_mm", d)

    @classmethod
    def from_point_normal(cls, point_mm: ArrayLike, normal: ArrayLike) -> LaserPlane:
        """The plane through ``point_mm`` (camera frame) with ``normal``."""
        n = np.asarray(normal, dtype=np.float64)
        return cls(n, float(n @ np.asarray(point_mm, dtype=np.float64)))


def intersect_rays_plane(rays: ArrayLike, plane: LaserPlane) -> FloatArray:
    """Points (N, 3) where camera rays (N, 3) through the origin meet ``plane`` (camera frame).

    Rays nearly parallel to the plane, or meeting it behind the camera, give NaN."""
    r = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    denom = r @ plane.normal
    with np.errstate(invalid="ignore", divide="ignore"):
        t = plane.distance_mm / denom
    bad = ~np.isfinite(t) | (np.abs(denom) < _MIN_RAY_PLANE_COS) | (t <= 0)
    t = np.where(bad, np.nan, t)
    return r * t[:, None]


def stripe_pixels(
    position_px: ArrayLike, *, rows: bool = False, index: ArrayLike | None = None
) -> FloatArray:
    """Pixel coordinates (N, 2) = (u, v) of a stripe's per-column (or per-row) centres.

    ``position_px`` (N,) is the extractor's subpixel position: a row for column ``index[i]``
    (or, with ``rows=True``, a column for row ``index[i]``); ``index`` defaults to ``0..N-1``
    (a full-frame result; pass ``StripeResult.index`` for an ROI). NaN positions give NaN."""
    pos = np.asarray(position_px, dtype=np.float64).ravel()
    idx = (
        np.arange(pos.size, dtype=np.float64)
        if index is None
        else np.asarray(index, dtype=np.float64).ravel()
    )
    if idx.shape != pos.shape:
        raise GeometryError(f"index has {idx.size} entries for {pos.size} stripe positions")
    idx = np.where(np.isfinite(pos), idx, np.nan)
    return np.column_stack([pos, idx] if rows else [idx, pos])


def design_camera_pose(standoff_mm: float = 200.0, baseline_mm: float = 100.0) -> RigidTransform:
    """The head's design camera pose, sensor -> camera (``p_cam = R p_s + t``, mm).

    The camera centre is at ``(0, -baseline, standoff)`` in the sensor frame, its optical axis
    through the sensor origin, its x axis along ``x_s`` (so the stripe runs along image rows).
    """
    if not (standoff_mm > 0 and baseline_mm > 0):
        raise GeometryError(
            f"standoff and baseline must be > 0 mm, got {standoff_mm}, {baseline_mm}"
        )
    centre = np.array([0.0, -baseline_mm, standoff_mm])
    z_c = -centre / np.linalg.norm(centre)
    x_c = np.array([1.0, 0.0, 0.0]) - z_c[0] * z_c
    x_c /= np.linalg.norm(x_c)
    y_c = np.cross(z_c, x_c)
    rot = np.vstack([x_c, y_c, z_c])
    return RigidTransform(rot, -rot @ centre)


def _apply(t: RigidTransform, p: FloatArray) -> FloatArray:
    # RigidTransform.apply refuses NaN; invalid stripe points must pass through as NaN.
    out: FloatArray = p @ t.rotation.T + t.translation_mm
    return out


@dataclass(frozen=True, eq=False)
class SensorModel:
    """Everything needed to turn stripe pixels into cell points (see the module docstring).

    ``camera_pose``: sensor -> camera; ``mount``: sensor -> carriage (the hand-eye result).
    """

    intrinsics: CameraIntrinsics
    laser_plane: LaserPlane
    camera_pose: RigidTransform
    mount: RigidTransform

    def pixels_to_camera(self, uv_px: ArrayLike) -> FloatArray:
        """Camera-frame points (N, 3) mm of stripe pixels (N, 2) on the laser sheet."""
        return intersect_rays_plane(self.intrinsics.rays(uv_px), self.laser_plane)

    def camera_to_sensor(self, points_camera_mm: ArrayLike) -> FloatArray:
        """Camera-frame points (N, 3) -> sensor frame (N, 3), mm."""
        return _apply(
            self.camera_pose.inverse(),
            np.asarray(points_camera_mm, dtype=np.float64).reshape(-1, 3),
        )

    def pixels_to_sensor(self, uv_px: ArrayLike) -> FloatArray:
        """Sensor-frame points (N, 3) mm of stripe pixels (N, 2)."""
        return self.camera_to_sensor(self.pixels_to_camera(uv_px))

    def check_frame(
        self,
        frame_shape: tuple[int, int] | None,
        uv_px: FloatArray | None = None,
    ) -> None:
        """Refuse (:class:`~cellctl.vision.stripe.FrameError`) a frame of another size than
        the camera was calibrated for (``frame_shape`` (height, width) px), and stripe pixels
        ``uv_px`` (N, 2) outside the calibrated image: the intrinsics would map them to the
        wrong rays. O(N) over the stripe, not the frame."""
        w, h = self.intrinsics.width, self.intrinsics.height
        if frame_shape is not None and tuple(frame_shape) != (h, w):
            raise FrameError(
                f"frame is {frame_shape[1]}x{frame_shape[0]} px but the sensor was calibrated "
                f"for {w}x{h} px (wrong camera, binning or ROI setting?)"
            )
        if uv_px is None:
            return
        finite = uv_px[np.all(np.isfinite(uv_px), axis=1)]
        if finite.size:
            u_lo, v_lo = finite.min(axis=0)
            u_hi, v_hi = finite.max(axis=0)
            if u_lo < -0.5 or v_lo < -0.5 or u_hi > w - 0.5 or v_hi > h - 0.5:
                raise FrameError(
                    f"stripe pixels u {u_lo:.1f}..{u_hi:.1f}, v {v_lo:.1f}..{v_hi:.1f} lie "
                    f"outside the calibrated {w}x{h} px image"
                )

    def stripe_to_sensor(
        self,
        position_px: ArrayLike,
        *,
        rows: bool = False,
        index: ArrayLike | None = None,
        frame_shape: tuple[int, int] | None = None,
    ) -> FloatArray:
        """Sensor-frame points (N, 3) mm of an extracted stripe (NaN rows where invalid);
        ``rows``/``index`` as in :func:`stripe_pixels`; ``frame_shape`` (height, width) px of
        the frame, checked against the calibrated image size when given (FrameError)."""
        uv = stripe_pixels(position_px, rows=rows, index=index)
        self.check_frame(frame_shape, uv)
        return self.pixels_to_sensor(uv)

    def sensor_to_cell(
        self, points_sensor_mm: ArrayLike, readings_mm: ArrayLike, r_deg: float = 0.0
    ) -> FloatArray:
        """Sensor-frame points (N, 3) -> cell (readings) frame at axis readings
        ``(x, y, z)`` mm and R angle ``r_deg``: ``q + R_z(r) (R_m p_s + t_m)``."""
        q = np.asarray(readings_mm, dtype=np.float64).ravel()
        if q.shape != (3,) or not np.all(np.isfinite(q)) or not np.isfinite(r_deg):
            raise GeometryError(
                f"axis readings must be three finite values (x, y, z) mm and a finite R "
                f"angle, got {q.tolist()}, r_deg={r_deg!r}"
            )
        p_carriage = _apply(
            self.mount, np.asarray(points_sensor_mm, dtype=np.float64).reshape(-1, 3)
        )
        rz = Rotation.from_euler("z", float(r_deg), degrees=True).as_matrix()
        out: FloatArray = p_carriage @ rz.T + q
        return out

    def stripe_to_cell(
        self,
        position_px: ArrayLike,
        readings_mm: ArrayLike,
        r_deg: float = 0.0,
        *,
        rows: bool = False,
        index: ArrayLike | None = None,
        frame_shape: tuple[int, int] | None = None,
    ) -> FloatArray:
        """Cell (readings) frame points (N, 3) mm of an extracted stripe at a gantry pose
        (axis readings ``(x, y, z)`` mm, R angle ``r_deg``); ``frame_shape`` as in
        :meth:`stripe_to_sensor`."""
        return self.sensor_to_cell(
            self.stripe_to_sensor(position_px, rows=rows, index=index, frame_shape=frame_shape),
            readings_mm,
            r_deg,
        )

    def camera_to_carriage(self) -> RigidTransform:
        """The composite camera -> carriage transform (what the hand-eye really fixes)."""
        return self.mount.compose(self.camera_pose.inverse())
