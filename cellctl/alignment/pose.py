"""Shared pieces of the iterative fits: input checks and a local six-parameter pose.

The optimizers (simplex, minimax, RPS) search a pose near a base transform T0 with six
parameters x = (L*omega, tau), all in mm:

    T(x): p -> R(omega) (T0(p) - c) + c + tau

``c`` is the centroid of the design points, so rotation and translation are decoupled at the
optimum; ``omega`` is a rotation vector (rad) about ``c`` and ``L`` the radius of gyration of
the design points about ``c`` (mm). Scaling the rotation by ``L`` makes one unit of every
parameter move the points by about one millimetre, so a single simplex size (and a single
``xatol``) fits all six parameters. At x = 0 the pose is T0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from cellctl.errors import FitError
from cellctl.geometry.transforms import RigidTransform, validate_points

FloatArray = NDArray[np.float64]

# Second over first singular value of the centred points: below it the points lie on a line
# (or coincide) and the rotation about that line is undetermined.
COLLINEAR_RATIO = 1e-9


def check_not_collinear(points: FloatArray, name: str) -> None:
    """FitError if the points (N, 3) are collinear or coincide: no unique rotation."""
    centred = points - points.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0.0 or sv[1] / sv[0] < COLLINEAR_RATIO:
        raise FitError(
            f"{name} are collinear or coincide (singular values of the centred points "
            f"{np.array2string(sv, precision=4)} mm): the rotation about their line is undetermined"
        )


def validate_fit_inputs(
    measured_mm: ArrayLike, design_mm: ArrayLike, min_points: int = 3
) -> tuple[FloatArray, FloatArray]:
    """Both point sets as (N, 3) float64, same N >= ``min_points``, finite, not collinear."""
    measured = validate_points(measured_mm, "measured_mm", min_points, error=FitError)
    design = validate_points(design_mm, "design_mm", min_points, error=FitError)
    if measured.shape != design.shape:
        raise FitError(
            f"measured_mm and design_mm must hold the same points: shapes {measured.shape} "
            f"and {design.shape}"
        )
    check_not_collinear(design, "design_mm points")
    check_not_collinear(measured, "measured_mm points")
    return measured, design


@dataclass(frozen=True, eq=False)
class LocalPose:
    """Six-parameter pose around ``base`` (see the module docstring). Lengths in mm."""

    base: RigidTransform
    center_mm: FloatArray
    length_mm: float

    @classmethod
    def around(cls, base: RigidTransform, design_mm: FloatArray) -> LocalPose:
        center = design_mm.mean(axis=0)
        length = float(np.sqrt(np.mean(np.sum((design_mm - center) ** 2, axis=1))))
        return cls(base, center, length)

    def rotation(self, x: FloatArray) -> FloatArray:
        """R(omega) for parameters x (6,), omega = x[:3] / L."""
        return np.asarray(Rotation.from_rotvec(x[:3] / self.length_mm).as_matrix())

    def moved(self, based_mm: FloatArray, x: FloatArray) -> FloatArray:
        """Points already mapped by ``base`` (N, 3), moved by the local pose x (hot path)."""
        return (based_mm - self.center_mm) @ self.rotation(x).T + (self.center_mm + x[3:])

    def transform(self, x: FloatArray) -> RigidTransform:
        """The full measured -> design transform T(x)."""
        r = self.rotation(x)
        rot = r @ self.base.rotation
        trans = r @ (self.base.translation_mm - self.center_mm) + self.center_mm + x[3:]
        return RigidTransform(rot, trans)

    def jacobian(self, based_mm: FloatArray, x: FloatArray) -> FloatArray:
        """Exact d(moved points)/dx, shape (N, 3, 6), for points already mapped by ``base``.

        With p = R(omega)(q - c) + c + tau and omega = x[:3] / L, a change d(omega) rotates
        p - c - tau by J_l(omega) d(omega) (J_l: left Jacobian of SO(3); scipy has no
        function for it), so dp/dx[:3] = -[R (q - c)]_x J_l(omega) / L and dp/dtau = I.
        """
        omega = x[:3] / self.length_mm
        theta = float(np.linalg.norm(omega))
        k = _skew(omega)
        if theta < 1e-3:
            # Series of (1 - cos t)/t^2 and (t - sin t)/t^3; truncation error < t^4/720.
            c1 = 0.5 - theta**2 / 24.0
            c2 = 1.0 / 6.0 - theta**2 / 120.0
        else:
            c1 = (1.0 - np.cos(theta)) / theta**2
            c2 = (theta - np.sin(theta)) / theta**3
        j_left = np.eye(3) + c1 * k + c2 * (k @ k)
        rq = (based_mm - self.center_mm) @ self.rotation(x).T
        jac = np.empty((rq.shape[0], 3, 6))
        jac[:, :, :3] = -np.einsum("nij,jk->nik", _skew(rq), j_left) / self.length_mm
        jac[:, :, 3:] = np.eye(3)
        return jac


def _skew(v: FloatArray) -> FloatArray:
    """Cross-product matrices [v]_x of vectors (..., 3) -> (..., 3, 3)."""
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out
