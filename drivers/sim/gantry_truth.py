"""The gantry's true installation errors, simulated from the mechanics.

This module is the physical truth of the virtual cell's gantry. It is written from the machine's
mechanics (rails, carriages, a rigid beam, a tilted ram, ball screws), *not* from the paper's
compensation equations, so that a compensation model fitted by ``cellctl`` is checked against an
independent truth instead of echoing itself.

Frames and units
----------------
Cell frame, millimetres: rail X1 is the reference X axis, through the origin, direction
``e_x``; rail X2 lies nominally parallel to it at ``rail_spacing_mm`` (2190 mm) in +y; z is up.

Mechanics (all vectors in the cell frame)
-----------------------------------------
- X1 carriage:  ``A(x) = k_x1 * x * e_x``
- X2 carriage:  ``B(x) = (0, L, 0) + h + k_x2 * x * d2``  (``h`` origin offset, ``d2`` unit)
  Both carriages are driven together and read the same position ``x``.
- Y beam: the rigid straight segment from ``A`` to ``B``; unit direction ``u = (B - A)/|B - A|``.
- Y carriage: ``C = A + (k_y * y - s_y) * u``; its zero lies ``s_y`` from the X1 rail (it travels
  ``k_y * y`` along the beam from there).
- Z ram: unit direction ``r`` near ``e_z``; tool (measured) point
  ``P = C + (k_z * z) * r - s_z * e_z`` (the ram's zero is ``s_z`` below the beam).

With :meth:`InstallationErrors.none` the readings are the true coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

RAIL_SPACING_MM: float = 2190.0
"""Nominal distance between rails X1 and X2 (gantry specification in the paper), mm."""

_E_X = np.array([1.0, 0.0, 0.0])
_E_Z = np.array([0.0, 0.0, 1.0])


class GantryTruthError(ValueError):
    """Bad input to the gantry truth: wrong shape, non-finite, or a point the axes cannot reach."""


def _unit(v: ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GantryTruthError(f"{name} must be a finite 3-vector, got {a!r}")
    n = float(np.linalg.norm(a))
    if abs(n - 1.0) > 1e-9:
        raise GantryTruthError(f"{name} must be a unit vector (norm {n!r})")
    return a


def _tilted(rng: np.random.Generator, axis: FloatArray, max_tilt_deg: float) -> FloatArray:
    """``axis`` tilted by a uniform angle in [0, max_tilt_deg] towards a random direction."""
    azimuth = rng.uniform(0.0, 2.0 * np.pi)
    # A rotation axis perpendicular to ``axis``: any tilt direction is equally likely.
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    p = np.cross(axis, helper)
    p /= np.linalg.norm(p)
    q = np.cross(axis, p)
    rot_axis = np.cos(azimuth) * p + np.sin(azimuth) * q
    tilt = np.radians(rng.uniform(0.0, max_tilt_deg))
    out: FloatArray = Rotation.from_rotvec(tilt * rot_axis).apply(axis)
    return out / np.linalg.norm(out)


@dataclass(frozen=True, eq=False)
class InstallationErrors:
    """The gantry's true installation errors (cell frame, mm; scale factors dimensionless).

    ``x2_origin_offset_mm``: offset ``h`` of rail X2's origin from its ideal point (0, L, 0).
    ``x2_direction``: unit direction of rail X2 (ideally ``e_x``).
    ``z_direction``: unit direction of the Z ram (ideally ``e_z``).
    ``s_y_mm``: offset of the Y zero from the X1 rail along the beam.
    ``s_z_mm``: offset of the ram's zero below the beam.
    ``k_*``: ball-screw scale factors: reading ``q`` moves the axis ``k * q`` for real.
    """

    x2_origin_offset_mm: FloatArray = field(default_factory=lambda: np.zeros(3))
    x2_direction: FloatArray = field(default_factory=lambda: _E_X.copy())
    z_direction: FloatArray = field(default_factory=lambda: _E_Z.copy())
    s_y_mm: float = 0.0
    s_z_mm: float = 0.0
    k_x1: float = 1.0
    k_x2: float = 1.0
    k_y: float = 1.0
    k_z: float = 1.0
    rail_spacing_mm: float = RAIL_SPACING_MM

    def __post_init__(self) -> None:
        h = np.asarray(self.x2_origin_offset_mm, dtype=float)
        if h.shape != (3,) or not np.all(np.isfinite(h)):
            raise GantryTruthError(f"x2_origin_offset_mm must be a finite 3-vector, got {h!r}")
        object.__setattr__(self, "x2_origin_offset_mm", h)
        object.__setattr__(self, "x2_direction", _unit(self.x2_direction, "x2_direction"))
        object.__setattr__(self, "z_direction", _unit(self.z_direction, "z_direction"))
        for name in ("s_y_mm", "s_z_mm", "k_x1", "k_x2", "k_y", "k_z", "rail_spacing_mm"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise GantryTruthError(f"{name} must be finite, got {v!r}")
            object.__setattr__(self, name, v)
        for name in ("k_x1", "k_x2", "k_y", "k_z"):
            if not 0.9 < getattr(self, name) < 1.1:
                raise GantryTruthError(
                    f"{name} = {getattr(self, name)!r} is not a ball-screw scale factor near 1"
                )
        if self.rail_spacing_mm <= 0.0:
            raise GantryTruthError(f"rail_spacing_mm must be > 0, got {self.rail_spacing_mm!r}")
        if float(self.x2_direction[0]) < 0.99 or float(self.z_direction[2]) < 0.99:
            raise GantryTruthError("x2_direction must be near +x and z_direction near +z")

    def as_dict(self) -> dict[str, float | list[float]]:
        """Plain JSON-friendly values (mm, unit vectors, scale factors)."""
        return {
            "x2_origin_offset_mm": [float(v) for v in self.x2_origin_offset_mm],
            "x2_direction": [float(v) for v in self.x2_direction],
            "z_direction": [float(v) for v in self.z_direction],
            "s_y_mm": self.s_y_mm,
            "s_z_mm": self.s_z_mm,
            "k_x1": self.k_x1,
            "k_x2": self.k_x2,
            "k_y": self.k_y,
            "k_z": self.k_z,
            "rail_spacing_mm": self.rail_spacing_mm,
        }

    @classmethod
    def none(cls, rail_spacing_mm: float = RAIL_SPACING_MM) -> InstallationErrors:
        """A perfect gantry: readings equal true coordinates."""
        return cls(rail_spacing_mm=rail_spacing_mm)

    @classmethod
    def random(cls, rng: np.random.Generator, scale: float = 1.0) -> InstallationErrors:
        """Realistic random errors; ``scale`` multiplies every magnitude (0 gives :meth:`none`).

        Magnitudes at ``scale=1`` (uniform draws): each component of ``h`` within +-2.5 mm,
        rail X2 tilted up to 0.01 deg, the ram up to 0.4 deg, ``s_y`` in [0, 400] mm, ``s_z`` in
        [0, 50] mm, each ``k`` within +-400 ppm. (The paper's Table 3 lies in these ranges.)
        """
        if not np.isfinite(scale) or scale < 0.0:
            raise GantryTruthError(f"scale must be finite and >= 0, got {scale!r}")
        h = rng.uniform(-2.5, 2.5, size=3) * scale
        d2 = _tilted(rng, _E_X, 0.01 * scale)
        r = _tilted(rng, _E_Z, 0.4 * scale)
        s_y = rng.uniform(0.0, 400.0) * scale
        s_z = rng.uniform(0.0, 50.0) * scale
        k = 1.0 + rng.uniform(-400e-6, 400e-6, size=4) * scale
        return cls(
            x2_origin_offset_mm=h,
            x2_direction=d2,
            z_direction=r,
            s_y_mm=s_y,
            s_z_mm=s_z,
            k_x1=k[0],
            k_x2=k[1],
            k_y=k[2],
            k_z=k[3],
        )

    @classmethod
    def paper_table3(cls) -> InstallationErrors:
        """Errors of the magnitude the paper identified (its Table 3), read physically.

        Interpretation (the paper's text is ambiguous): the angles theta and psi are the angles of
        rail X2 and of the ram to the cell axes, so their cosines are the unit directions; the
        ball-screw row is scrambled in the text, and its four printed values are assigned to
        ``k_x1, k_x2, k_y, k_z`` in printed order. Own copy of the numbers (no ``cellctl``).
        """
        theta = np.radians([0.004241, 89.996520, 89.997580])
        psi = np.radians([90.056710, 89.618786, 0.385410])
        d2 = np.cos(theta)
        r = np.cos(psi)
        return cls(
            x2_origin_offset_mm=np.array([0.206945, -1.257603, -2.472651]),
            x2_direction=d2 / np.linalg.norm(d2),
            z_direction=r / np.linalg.norm(r),
            s_y_mm=302.385254,
            s_z_mm=23.581665,
            k_x1=1.000232,
            k_x2=0.999656,
            k_y=1.000137,
            k_z=0.999828,
        )


def _as_points(a: ArrayLike, name: str) -> FloatArray:
    p = np.asarray(a, dtype=float)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise GantryTruthError(f"{name} must have shape (..., 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise GantryTruthError(f"{name} must be finite")
    return p


class VirtualGantry:
    """The physical gantry: axis readings -> true tool point, and back. Cell frame, mm."""

    def __init__(self, errors: InstallationErrors | None = None) -> None:
        self.errors = errors if errors is not None else InstallationErrors.none()
        e = self.errors
        self._x2_origin = np.array([0.0, e.rail_spacing_mm, 0.0]) + e.x2_origin_offset_mm

    def carriage_points_mm(self, readings: ArrayLike) -> dict[str, FloatArray]:
        """True points of the X1 carriage ``A``, X2 carriage ``B``, Y carriage ``C`` and tool
        point ``P`` for readings (..., 3) = (x, y, z) in mm. Each value has shape (..., 3)."""
        q = _as_points(readings, "readings")
        e = self.errors
        x, y, z = q[..., 0:1], q[..., 1:2], q[..., 2:3]
        a = (e.k_x1 * x) * _E_X
        b = self._x2_origin + (e.k_x2 * x) * e.x2_direction
        beam = b - a
        u = beam / np.linalg.norm(beam, axis=-1, keepdims=True)
        c = a + (e.k_y * y - e.s_y_mm) * u
        p = c + (e.k_z * z) * e.z_direction - e.s_z_mm * _E_Z
        return {"x1_carriage": a, "x2_carriage": b, "y_carriage": c, "tool": p}

    def tool_point_mm(self, readings: ArrayLike) -> FloatArray:
        """The true point the sensor measures when the axes read ``readings`` (..., 3), mm."""
        return self.carriage_points_mm(readings)["tool"]

    def jacobian(self, readings: ArrayLike) -> FloatArray:
        """d(tool point)/d(readings), shape (..., 3, 3): column j is the derivative by axis j."""
        q = _as_points(readings, "readings")
        e = self.errors
        x, y = q[..., 0:1], q[..., 1:2]
        a = (e.k_x1 * x) * _E_X
        beam = self._x2_origin + (e.k_x2 * x) * e.x2_direction - a
        length = np.linalg.norm(beam, axis=-1, keepdims=True)
        u = beam / length
        dbeam_dx = e.k_x2 * e.x2_direction - e.k_x1 * _E_X
        # derivative of a normalized vector: (I - u u^T) d(beam) / |beam|
        du_dx = (dbeam_dx - np.sum(u * dbeam_dx, axis=-1, keepdims=True) * u) / length
        t = e.k_y * y - e.s_y_mm
        d_dx = e.k_x1 * _E_X + t * du_dx
        d_dy = e.k_y * u
        d_dz = np.broadcast_to(e.k_z * e.z_direction, d_dx.shape)
        return np.stack([d_dx, d_dy, d_dz], axis=-1)

    def readings_for_point_mm(
        self, points: ArrayLike, *, tol_mm: float = 1e-11, max_iter: int = 30
    ) -> FloatArray:
        """Axis readings (..., 3) at which the sensor measures the true ``points`` (..., 3), mm.

        Vectorized Newton iteration on the analytic Jacobian (the map is a small perturbation of
        the identity, so it converges in a few steps from ``readings = points``). Raises
        :class:`GantryTruthError` if some point does not converge to ``tol_mm``.
        """
        target = _as_points(points, "points")
        q = target.copy()
        residual = np.full(target.shape[:-1], np.inf)
        for _ in range(max_iter):
            diff = target - self.tool_point_mm(q)
            residual = np.linalg.norm(diff, axis=-1)
            if np.all(residual <= tol_mm):
                return q
            step = np.linalg.solve(self.jacobian(q), diff[..., None])[..., 0]
            q = q + step
            if not np.all(np.isfinite(q)):
                break
        worst = float(np.nanmax(residual)) if residual.size else float("nan")
        raise GantryTruthError(
            f"no axis readings reach the point(s) to {tol_mm} mm after {max_iter} iterations "
            f"(worst residual {worst:.3g} mm)"
        )
