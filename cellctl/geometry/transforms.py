"""Rigid transforms (proper rotation + translation) and point-array validation.

Frames: a :class:`RigidTransform` maps coordinates of a point given in a source frame into a
target frame, ``p_target = rotation @ p_source + translation_mm``. In the alignment modules the
source is the measurement (cell) frame and the target the design (part) frame. Lengths are in
millimetres; rotation vectors in radians (public ``*_deg`` helpers say so in their names).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from cellctl.errors import CellctlError, GeometryError

# A rotation matrix built by SVD, composition or scipy is orthonormal to ~1e-15; 1e-9 accepts
# any honestly computed rotation (also after thousands of compositions) and still rejects
# matrices that carry a scale or shear a user could have typed by mistake.
ORTHONORMAL_TOL = 1e-9

FloatArray = NDArray[np.float64]


def _as_float_array(value: ArrayLike, name: str, error: type[CellctlError]) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be numeric, got {value!r:.80}") from exc
    return arr


def _readonly(arr: FloatArray) -> FloatArray:
    arr = np.array(arr, dtype=np.float64, copy=True)
    arr.setflags(write=False)
    return arr


def validate_points(
    points: ArrayLike,
    name: str,
    min_points: int = 1,
    *,
    error: type[CellctlError] = GeometryError,
) -> FloatArray:
    """Return ``points`` as a fresh float64 ``(N, 3)`` array (mm) or raise ``error``.

    Checks: numeric, two-dimensional with three columns, at least ``min_points`` rows, all
    finite. ``name`` appears in the message (e.g. ``"measured_mm"``). The geometry modules raise
    :class:`GeometryError`, the alignment modules pass ``error=FitError``.
    """
    arr = _as_float_array(points, name, error)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise error(f"{name} must have shape (N, 3) (points x xyz in mm), got shape {arr.shape}")
    if arr.shape[0] < min_points:
        raise error(f"{name} needs at least {min_points} points, got {arr.shape[0]}")
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        raise error(f"{name} contains a non-finite value (NaN or inf) in row {row}: {arr[row]}")
    return arr


def validate_point(
    point: ArrayLike, name: str, *, error: type[CellctlError] = GeometryError
) -> FloatArray:
    """Return one point as a fresh float64 ``(3,)`` array (mm) or raise ``error``."""
    arr = _as_float_array(point, name, error)
    if arr.shape != (3,):
        raise error(f"{name} must be one point of shape (3,) in mm, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise error(f"{name} contains a non-finite value (NaN or inf): {arr}")
    return arr


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """``p_target = rotation @ p_source + translation_mm`` (mm).

    ``rotation`` must be a proper rotation (orthonormal within :data:`ORTHONORMAL_TOL`,
    determinant +1); reflections, scalings and shears raise :class:`GeometryError`. The arrays
    are stored as read-only copies, so a transform can be shared safely.
    """

    rotation: FloatArray
    translation_mm: FloatArray

    def __post_init__(self) -> None:
        rot = _as_float_array(self.rotation, "rotation", GeometryError)
        trans = _as_float_array(self.translation_mm, "translation_mm", GeometryError)
        if rot.shape != (3, 3):
            raise GeometryError(f"rotation must have shape (3, 3), got {rot.shape}")
        if trans.shape != (3,):
            raise GeometryError(f"translation_mm must have shape (3,), got {trans.shape}")
        if not (np.isfinite(rot).all() and np.isfinite(trans).all()):
            raise GeometryError("rotation and translation_mm must be finite (no NaN or inf)")
        ortho_err = float(np.abs(rot.T @ rot - np.eye(3)).max())
        if ortho_err > ORTHONORMAL_TOL:
            raise GeometryError(
                f"rotation is not orthonormal: max |R^T R - I| = {ortho_err:.3g} "
                f"(tolerance {ORTHONORMAL_TOL:g})"
            )
        det = float(np.linalg.det(rot))
        if det < 0.0:
            raise GeometryError(
                f"rotation has determinant {det:.6f}: a reflection is not a rigid motion"
            )
        object.__setattr__(self, "rotation", _readonly(rot))
        object.__setattr__(self, "translation_mm", _readonly(trans))

    @classmethod
    def identity(cls) -> RigidTransform:
        """The transform that leaves every point where it is."""
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_rotvec(cls, rotvec_rad: ArrayLike, translation_mm: ArrayLike) -> RigidTransform:
        """Rotation vector (axis times angle, rad) followed by a translation (mm)."""
        rv = _as_float_array(rotvec_rad, "rotvec_rad", GeometryError)
        if rv.shape != (3,) or not np.isfinite(rv).all():
            raise GeometryError(f"rotvec_rad must be a finite vector of shape (3,), got {rv!r}")
        rot = np.asarray(Rotation.from_rotvec(rv).as_matrix(), dtype=np.float64)
        return cls(rot, _as_float_array(translation_mm, "translation_mm", GeometryError))

    @classmethod
    def from_matrix(cls, m4: ArrayLike) -> RigidTransform:
        """From a 4x4 homogeneous matrix ``[[R, t], [0, 0, 0, 1]]`` (t in mm); validated."""
        m = _as_float_array(m4, "m4", GeometryError)
        if m.shape != (4, 4):
            raise GeometryError(f"homogeneous matrix must have shape (4, 4), got {m.shape}")
        if not np.isfinite(m).all():
            raise GeometryError("homogeneous matrix contains a non-finite value (NaN or inf)")
        if np.abs(m[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > ORTHONORMAL_TOL:
            raise GeometryError(f"homogeneous matrix last row must be [0, 0, 0, 1], got {m[3]}")
        return cls(m[:3, :3], m[:3, 3])

    def as_rotvec(self) -> FloatArray:
        """Rotation vector (rad), shape (3,), angle in [0, pi]."""
        return np.asarray(Rotation.from_matrix(self.rotation).as_rotvec(), dtype=np.float64)

    def as_matrix(self) -> FloatArray:
        """4x4 homogeneous matrix (translation in mm)."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation_mm
        return m

    def apply(self, points_mm: ArrayLike) -> FloatArray:
        """Map points of shape (..., 3) (mm) from the source into the target frame."""
        p = _as_float_array(points_mm, "points_mm", GeometryError)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise GeometryError(f"points_mm must have shape (..., 3), got {p.shape}")
        return p @ self.rotation.T + self.translation_mm

    def inverse(self) -> RigidTransform:
        """The transform from the target back into the source frame."""
        rt = self.rotation.T
        return RigidTransform(rt, -(rt @ self.translation_mm))

    def compose(self, other: RigidTransform) -> RigidTransform:
        """``self o other``: first ``other``, then ``self``."""
        return RigidTransform(
            self.rotation @ other.rotation,
            self.rotation @ other.translation_mm + self.translation_mm,
        )

    def rotation_angle_deg(self) -> float:
        """Angle of the rotation (degrees, in [0, 180])."""
        return float(np.degrees(Rotation.from_matrix(self.rotation).magnitude()))

    def __repr__(self) -> str:
        rv = np.degrees(self.as_rotvec())
        return (
            f"RigidTransform(rotvec_deg={np.array2string(rv, precision=6)}, "
            f"translation_mm={np.array2string(self.translation_mm, precision=4)})"
        )
