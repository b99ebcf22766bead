"""Circle through three 3D points and its intersection with a horizontal plane z = const.

This is the paper's construction for the lower-arm points P5 and P6 (sec. 5.3): the SCARA
presents the lower arm in three poses, the laser head measures one point per pose, the circle
through the three points is the arc the point travels on, and the feature is where that arc
crosses the design plane z = -78.2 mm. Of the (usually two) crossings the one nearest the
nominal position is taken.

All coordinates in mm, in whatever frame the three points are given (the evaluation passes
points already transformed into the design frame, so ``z_mm`` is a design-frame height).
The scalar functions raise :class:`CollinearPointsError` / :class:`CircleMissesPlaneError`; the
batch function (Monte Carlo) returns NaN rows instead, without a Python loop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.errors import CircleMissesPlaneError, CollinearPointsError, GeometryError
from cellctl.geometry.transforms import validate_point

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Twice the triangle area over the squared longest edge (a scale-free flatness measure:
# 0.866 for an equilateral triangle, 0 for collinear points). Below this the circumcentre is
# dominated by rounding: a 100 mm triangle at 1e-9 is off the line by 1e-7 mm.
COLLINEAR_TOL = 1e-9
# Sine of the angle between the circle's plane and the horizontal. Below it the circle is
# treated as lying in a plane z = const, where "the" crossing with another such plane is
# either empty or the whole circle.
PARALLEL_TOL = 1e-9
# Relative slack on the tangent case: a plane that touches the circle's top or bottom to
# within rounding (|z - zc| <= r s (1 + 1e-12)) yields the touching point instead of an error.
TANGENT_TOL = 1e-12


@dataclass(frozen=True, eq=False)
class Circle3D:
    """A circle in space: centre (mm), radius (mm) and unit normal of its plane.

    The normal's sign follows the right-hand rule for the points a -> b -> c it was built from.
    """

    center_mm: FloatArray
    radius_mm: float
    normal: FloatArray

    def __post_init__(self) -> None:
        center = validate_point(self.center_mm, "center_mm")
        normal = validate_point(self.normal, "normal")
        radius = float(self.radius_mm)
        if not (np.isfinite(radius) and radius > 0.0):
            raise GeometryError(f"radius_mm must be finite and > 0, got {self.radius_mm!r}")
        norm = float(np.linalg.norm(normal))
        if abs(norm - 1.0) > 1e-9:
            raise GeometryError(f"normal must be a unit vector, got |normal| = {norm:.12g}")
        center.setflags(write=False)
        normal.setflags(write=False)
        object.__setattr__(self, "center_mm", center)
        object.__setattr__(self, "normal", normal)
        object.__setattr__(self, "radius_mm", radius)

    def z_range_mm(self) -> tuple[float, float]:
        """Lowest and highest z (mm) the circle reaches."""
        half = self.radius_mm * float(np.hypot(self.normal[0], self.normal[1]))
        zc = float(self.center_mm[2])
        return zc - half, zc + half


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    # Component-wise on (B, 3) columns: about 3x faster than np.cross for the Monte Carlo sizes.
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _circles(
    a: FloatArray, b: FloatArray, c: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Circumcircles of (B, 3) triangles: centre, radius, unit normal, flatness ratio.

    Rows whose flatness is below COLLINEAR_TOL carry garbage (inf/NaN); callers mask them.
    """
    u = b - a
    v = c - a
    w = _cross(u, v)
    uu = np.einsum("ij,ij->i", u, u)
    vv = np.einsum("ij,ij->i", v, v)
    ww = np.einsum("ij,ij->i", w, w)
    uv = u - v
    longest2 = np.maximum(np.maximum(uu, vv), np.einsum("ij,ij->i", uv, uv))
    wn = np.sqrt(ww)
    with np.errstate(divide="ignore", invalid="ignore"):
        flatness = wn / longest2
        # Circumcentre relative to a: (|u|^2 v x w + |v|^2 w x u) / (2 |w|^2).
        offset = (uu[:, None] * _cross(v, w) + vv[:, None] * _cross(w, u)) / (2.0 * ww[:, None])
        normal = w / wn[:, None]
    flatness = np.where(np.isfinite(flatness), flatness, 0.0)
    radius = np.sqrt(np.einsum("ij,ij->i", offset, offset))
    return a + offset, radius, normal, flatness


def _plane_z_crossings(
    center: FloatArray, radius: FloatArray, normal: FloatArray, z_mm: float, nominal: FloatArray
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Crossing nearest ``nominal`` of each circle with z = z_mm.

    Returns (points, sine of the plane's tilt s, miss mask). In the circle's plane the unit
    direction of steepest ascent is g = (e_z - n_z n) / s with s = |n_xy|, along which z grows
    at rate s; the plane z = z_mm cuts the circle's plane in the horizontal line through
    F = C + lam g, lam = (z_mm - z_c) / s, with direction d = (n_y, -n_x, 0) / s, and the circle
    where |lam| <= r, at F +- sqrt(r^2 - lam^2) d.
    """
    nx, ny, nz = normal[:, 0], normal[:, 1], normal[:, 2]
    s = np.hypot(nx, ny)
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (z_mm - center[:, 2]) / s
        miss = ~(np.abs(lam) <= radius * (1.0 + TANGENT_TOL))
        half = np.sqrt(np.maximum(radius * radius - lam * lam, 0.0))
        fx = center[:, 0] - lam * nz * nx / s
        fy = center[:, 1] - lam * nz * ny / s
        dx = ny / s
        dy = -nx / s
    # Of F + k h d (k = +-1) the nearer to the nominal has k opposite in sign to d . (F - nom).
    side = dx * (fx - nominal[:, 0]) + dy * (fy - nominal[:, 1])
    k = np.where(side > 0.0, -1.0, 1.0)
    points = np.empty_like(center)
    points[:, 0] = fx + k * half * dx
    points[:, 1] = fy + k * half * dy
    points[:, 2] = z_mm  # exact: d is horizontal and F lies on the plane by construction
    return points, s, miss


def _batch_points(value: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{name} must be numeric, got {value!r:.80}") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise GeometryError(f"{name} must have shape (B, 3) (samples x xyz, mm), got {arr.shape}")
    return arr


def circle_through_points(a: ArrayLike, b: ArrayLike, c: ArrayLike) -> Circle3D:
    """The circle through three points (mm). :class:`CollinearPointsError` if (nearly) collinear.

    "Nearly" means twice the triangle's area over its longest edge squared is below
    :data:`COLLINEAR_TOL` (coincident points included).
    """
    pts = np.stack([validate_point(p, n) for p, n in ((a, "a"), (b, "b"), (c, "c"))])
    center, radius, normal, flatness = _circles(pts[0:1], pts[1:2], pts[2:3])
    if not flatness[0] >= COLLINEAR_TOL:
        raise CollinearPointsError(
            "the three points are (nearly) collinear or coincide, no circle passes through them: "
            f"a = {pts[0].tolist()}, b = {pts[1].tolist()}, c = {pts[2].tolist()} mm "
            f"(flatness 2*area/longest_edge^2 = {flatness[0]:.3g} < {COLLINEAR_TOL:g})"
        )
    return Circle3D(center[0], float(radius[0]), normal[0])


def circle_plane_z_intersection(circle: Circle3D, z_mm: float, nominal_mm: ArrayLike) -> FloatArray:
    """Where ``circle`` crosses the plane z = ``z_mm`` (mm); of two crossings the one nearest
    ``nominal_mm`` (3D distance). Returns shape (3,) with z exactly ``z_mm``.

    :class:`CircleMissesPlaneError` if the plane lies outside the circle's z range, or if the
    circle lies in a horizontal plane itself (no crossing, or the whole circle).
    """
    z = float(z_mm)
    if not np.isfinite(z):
        raise GeometryError(f"z_mm must be finite, got {z_mm!r}")
    nominal = validate_point(nominal_mm, "nominal_mm")
    points, s, miss = _plane_z_crossings(
        circle.center_mm[None, :],
        np.array([circle.radius_mm]),
        circle.normal[None, :],
        z,
        nominal[None, :],
    )
    if s[0] < PARALLEL_TOL:
        zc = float(circle.center_mm[2])
        raise CircleMissesPlaneError(
            f"the circle lies in a horizontal plane (z = {zc:.6f} mm, normal "
            f"{circle.normal.tolist()}), parallel to the plane z = {z} mm: no single crossing"
        )
    if miss[0]:
        zmin, zmax = circle.z_range_mm()
        raise CircleMissesPlaneError(
            f"the circle (centre {np.round(circle.center_mm, 6).tolist()} mm, radius "
            f"{circle.radius_mm:.6f} mm) reaches z in [{zmin:.6f}, {zmax:.6f}] mm; "
            f"the plane z = {z} mm does not cross it"
        )
    return points[0]


def lower_arm_point(
    p1: ArrayLike, p2: ArrayLike, p3: ArrayLike, z_mm: float, nominal_mm: ArrayLike
) -> FloatArray:
    """Lower-arm feature (paper sec. 5.3): circle through the three poses' points, crossed with
    z = ``z_mm``, crossing nearest ``nominal_mm``. All mm, one frame. Shape (3,)."""
    return circle_plane_z_intersection(circle_through_points(p1, p2, p3), z_mm, nominal_mm)


def lower_arm_points_batch(
    p1: ArrayLike, p2: ArrayLike, p3: ArrayLike, z_mm: float, nominal_mm: ArrayLike
) -> FloatArray:
    """Vectorized :func:`lower_arm_point` for B samples: p1, p2, p3 of shape (B, 3) (mm),
    ``nominal_mm`` (3,) or (B, 3). Returns (B, 3); rows where an input is non-finite, the
    points are collinear, the circle is horizontal or misses the plane are NaN (no exception,
    no Python loop). Shape errors and a bad ``z_mm``/``nominal_mm`` raise GeometryError.
    """
    a, b, c = (_batch_points(p, n) for p, n in ((p1, "p1"), (p2, "p2"), (p3, "p3")))
    if not (a.shape == b.shape == c.shape):
        raise GeometryError(
            f"p1, p2, p3 must have the same shape (B, 3), got {a.shape}, {b.shape}, {c.shape}"
        )
    nominal = np.asarray(nominal_mm, dtype=np.float64)
    if nominal.shape == (3,):
        nominal = np.broadcast_to(nominal, a.shape)
    if nominal.shape != a.shape or not np.isfinite(nominal).all():
        raise GeometryError(
            f"nominal_mm must be finite with shape (3,) or {a.shape}, got {nominal.shape}"
        )
    z = float(z_mm)
    if not np.isfinite(z):
        raise GeometryError(f"z_mm must be finite, got {z_mm!r}")
    center, radius, normal, flatness = _circles(a, b, c)
    points, s, miss = _plane_z_crossings(center, radius, normal, z, nominal)
    # Non-finite input rows fail every comparison above except ``miss``; mark them explicitly.
    finite = np.isfinite(a).all(axis=1) & np.isfinite(b).all(axis=1) & np.isfinite(c).all(axis=1)
    bad = ~finite | ~(flatness >= COLLINEAR_TOL) | ~(s >= PARALLEL_TOL) | miss
    points[bad] = np.nan
    return points
