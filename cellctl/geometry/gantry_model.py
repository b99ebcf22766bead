"""The paper's 3D installation-error model of the gantry (eq. 1-7): raw axis readings -> cell.

Frames and units
----------------
Cell frame, millimetres: rail X1 is the reference X axis through the origin, rail X2 lies
nominally parallel to it at ``l0_mm`` (2190 mm) in +y, z is the Z ram's nominal direction.
Raw readings ``(x, y, z)`` are the gantry's axis readings (as in the paper's Table 4; X1 and X2
are driven as one pair and both read ``x``). Compensated coordinates are the cell-frame point the
sensor actually measures. The derivation, and where the paper had to be interpreted, is in
``docs/gantry-model.md``.

The forward model (vector form of eq. 2-7)::

    X1' = k_x1 x,  X2' = k_x2 x,  Y' = k_y y - s_y,  Z' = k_z z          (ball screws, Y origin)
    C1 = (X1', 0, 0)                                                      (carriage on X1)
    C2 = (h_x, l0 + h_y, h_z) + X2' u,   u = (cos θx, cos θy, cos θz)     (carriage on X2, eq. 1)
    l  = |C2 - C1|                                                         (eq. 2)
    B  = C1 + (Y'/l) (C2 - C1)                                             (eq. 3-5)
    p  = B + Z' w - s_z e_z,   w = (cos ψx, cos ψy, cos ψz)                (eq. 6, 7 interpreted)

Parametrization: the free parameters are the *small* direction cosines (``cos_theta_y``,
``cos_theta_z``, ``cos_psi_x``, ``cos_psi_y``); the large one of each unit vector is derived
(``cos θx = sqrt(1 - cos²θy - cos²θz)``, ``cos ψz = sqrt(1 - cos²ψx - cos²ψy)``). Near θx = 0 the
angle itself would have a zero derivative; the small cosines are smooth and well conditioned for
least squares.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.errors import GeometryError

FloatArray = NDArray[np.float64]

L0_MM: float = 2190.0
"""Nominal distance between rails X1 and X2 (the paper's gantry specification), mm."""

PARAMETER_NAMES: tuple[str, ...] = (
    "h_x_mm",
    "h_y_mm",
    "h_z_mm",
    "cos_theta_y",
    "cos_theta_z",
    "cos_psi_x",
    "cos_psi_y",
    "s_y_mm",
    "s_z_mm",
    "k_x1",
    "k_x2",
    "k_y",
    "k_z",
)
"""The 13 model parameters, in the order of :meth:`GantryParameters.as_vector`."""

N_PARAMETERS: int = len(PARAMETER_NAMES)

TYPICAL_MAGNITUDE: Mapping[str, float] = {
    name: (1.0 if name.endswith("_mm") else 1e-3) for name in PARAMETER_NAMES
}
"""Typical size of each parameter's deviation from ideal (mm for offsets, 1e-3 for cosines and
``k - 1``). Used to scale Jacobian columns for rank and condition numbers and as step sizes."""

_IDEAL_VECTOR = np.array([0.0] * 9 + [1.0] * 4)

# Index constants keep the vectorized code readable.
(_HX, _HY, _HZ, _CTY, _CTZ, _CPX, _CPY, _SY, _SZ, _KX1, _KX2, _KY, _KZ) = range(N_PARAMETERS)


def _check_cosines(a: FloatArray, b: FloatArray, what: str) -> None:
    s = a * a + b * b
    if np.any(~np.isfinite(s)) or np.any(s >= 1.0):
        worst = float(np.nanmax(np.where(np.isfinite(s), s, np.inf)))
        raise GeometryError(
            f"direction cosines of {what} are not those of a unit vector near its nominal axis: "
            f"sum of squares of the small cosines = {worst!r} (must be < 1)"
        )


@dataclass(frozen=True)
class GantryParameters:
    """The 13 installation-error parameters (cell frame; mm, dimensionless cosines and scales).

    ``h_*_mm``: shift of rail X2's origin from its ideal point (0, l0, 0).
    ``cos_theta_y``, ``cos_theta_z``: direction cosines of rail X2 to Y and Z (cos θx derived).
    ``cos_psi_x``, ``cos_psi_y``: direction cosines of the Z ram to X and Y (cos ψz derived).
    ``s_y_mm``: Y origin offset along the beam from the crossing with rail X1.
    ``s_z_mm``: Z ram origin offset along -z.
    ``k_*``: ball-screw pitch coefficients (true travel = k * reading).
    ``l0_mm``: nominal rail spacing (a constant of the cell, not estimated).
    """

    h_x_mm: float = 0.0
    h_y_mm: float = 0.0
    h_z_mm: float = 0.0
    cos_theta_y: float = 0.0
    cos_theta_z: float = 0.0
    cos_psi_x: float = 0.0
    cos_psi_y: float = 0.0
    s_y_mm: float = 0.0
    s_z_mm: float = 0.0
    k_x1: float = 1.0
    k_x2: float = 1.0
    k_y: float = 1.0
    k_z: float = 1.0
    l0_mm: float = L0_MM

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            try:
                v = float(value)
            except (TypeError, ValueError) as exc:
                raise GeometryError(
                    f"gantry parameter {f.name} must be a number, got {value!r}"
                ) from exc
            if not math.isfinite(v):
                raise GeometryError(f"gantry parameter {f.name} must be finite, got {v!r}")
            object.__setattr__(self, f.name, v)
        for name in ("k_x1", "k_x2", "k_y", "k_z"):
            if not 0.5 < getattr(self, name) < 1.5:
                raise GeometryError(
                    f"ball-screw coefficient {name} = {getattr(self, name)!r} "
                    "is not a scale factor near 1"
                )
        if self.l0_mm <= 0.0:
            raise GeometryError(f"l0_mm must be > 0, got {self.l0_mm!r}")
        _check_cosines(np.array(self.cos_theta_y), np.array(self.cos_theta_z), "rail X2")
        _check_cosines(np.array(self.cos_psi_x), np.array(self.cos_psi_y), "the Z ram")

    @classmethod
    def ideal(cls, l0_mm: float = L0_MM) -> GantryParameters:
        """No installation error: :func:`compensate` is the identity."""
        return cls(l0_mm=l0_mm)

    @classmethod
    def from_paper_angles(
        cls,
        h_mm: ArrayLike,
        theta_deg: ArrayLike,
        psi_deg: ArrayLike,
        s_y_mm: float,
        s_z_mm: float,
        k: ArrayLike,
        l0_mm: float = L0_MM,
    ) -> GantryParameters:
        """From the paper's Table 3 quantities.

        ``h_mm`` = (h_x, h_y, h_z) mm; ``theta_deg`` = (θx, θy) of rail X2 and ``psi_deg`` =
        (ψx, ψy) of the Z ram, degrees (θz and ψz follow from eq. 1 and eq. 6, with the
        positive root); ``k`` = (k_x1, k_x2, k_y, k_z). A third angle may be passed and is then
        ignored (the printed θz, ψz are redundant; check them with :meth:`angles_deg`).
        """
        h = np.asarray(h_mm, dtype=float).reshape(-1)
        th = np.radians(np.asarray(theta_deg, dtype=float).reshape(-1))
        ps = np.radians(np.asarray(psi_deg, dtype=float).reshape(-1))
        kk = np.asarray(k, dtype=float).reshape(-1)
        if (
            h.shape != (3,)
            or th.shape[0] not in (2, 3)
            or ps.shape[0] not in (2, 3)
            or kk.shape != (4,)
        ):
            raise GeometryError(
                "from_paper_angles needs h_mm (3,), theta_deg (2,), psi_deg (2,) and k (4,)"
            )
        cx_t, cy_t = math.cos(th[0]), math.cos(th[1])
        rest = 1.0 - cx_t * cx_t - cy_t * cy_t
        if rest < -1e-15:
            raise GeometryError(
                f"theta_x, theta_y = {np.degrees(th[:2])} deg are no direction "
                "angles of a unit vector (eq. 1 has no real solution)"
            )
        cz_t = math.sqrt(max(rest, 0.0))  # eq. 1
        cx_p, cy_p = math.cos(ps[0]), math.cos(ps[1])
        return cls(
            h_x_mm=float(h[0]),
            h_y_mm=float(h[1]),
            h_z_mm=float(h[2]),
            cos_theta_y=cy_t,
            cos_theta_z=cz_t,
            cos_psi_x=cx_p,
            cos_psi_y=cy_p,
            s_y_mm=float(s_y_mm),
            s_z_mm=float(s_z_mm),
            k_x1=float(kk[0]),
            k_x2=float(kk[1]),
            k_y=float(kk[2]),
            k_z=float(kk[3]),
            l0_mm=l0_mm,
        )

    def x2_direction(self) -> FloatArray:
        """Unit direction of rail X2 (cos θx, cos θy, cos θz), cell frame."""
        cx = math.sqrt(1.0 - self.cos_theta_y**2 - self.cos_theta_z**2)
        return np.array([cx, self.cos_theta_y, self.cos_theta_z])

    def z_direction(self) -> FloatArray:
        """Unit direction of the Z ram (cos ψx, cos ψy, cos ψz), cell frame."""
        cz = math.sqrt(1.0 - self.cos_psi_x**2 - self.cos_psi_y**2)
        return np.array([self.cos_psi_x, self.cos_psi_y, cz])

    def angles_deg(self) -> dict[str, float]:
        """θx, θy, θz of rail X2 and ψx, ψy, ψz of the Z ram to the cell axes, degrees."""
        u = np.degrees(np.arccos(np.clip(self.x2_direction(), -1.0, 1.0)))
        w = np.degrees(np.arccos(np.clip(self.z_direction(), -1.0, 1.0)))
        return {
            "theta_x": float(u[0]),
            "theta_y": float(u[1]),
            "theta_z": float(u[2]),
            "psi_x": float(w[0]),
            "psi_y": float(w[1]),
            "psi_z": float(w[2]),
        }

    def as_vector(self) -> FloatArray:
        """The 13 parameters in :data:`PARAMETER_NAMES` order."""
        return np.array([getattr(self, n) for n in PARAMETER_NAMES], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        """``{name: value}`` for the 13 parameters (``l0_mm`` is not included)."""
        return {n: float(getattr(self, n)) for n in PARAMETER_NAMES}

    @classmethod
    def from_vector(cls, v: ArrayLike, l0_mm: float = L0_MM) -> GantryParameters:
        """Inverse of :meth:`as_vector`."""
        a = np.asarray(v, dtype=float)
        if a.shape != (N_PARAMETERS,):
            raise GeometryError(
                f"a gantry parameter vector has shape ({N_PARAMETERS},), got {a.shape}"
            )
        return cls(**{n: float(x) for n, x in zip(PARAMETER_NAMES, a, strict=True)}, l0_mm=l0_mm)

    @classmethod
    def from_mapping(cls, values: Mapping[str, float], l0_mm: float = L0_MM) -> GantryParameters:
        """From ``{name: value}`` with exactly the 13 :data:`PARAMETER_NAMES`."""
        missing = [n for n in PARAMETER_NAMES if n not in values]
        extra = sorted(set(values) - set(PARAMETER_NAMES))
        if missing or extra:
            raise GeometryError(f"gantry parameters: missing {missing}, unknown {extra}")
        return cls(**{n: values[n] for n in PARAMETER_NAMES}, l0_mm=l0_mm)

    def replace(self, **changes: float) -> GantryParameters:
        """A copy with some parameters changed (names from :data:`PARAMETER_NAMES`)."""
        unknown = sorted(set(changes) - {*PARAMETER_NAMES, "l0_mm"})
        if unknown:
            raise GeometryError(f"unknown gantry parameter(s) {unknown}")
        values: dict[str, float] = {**self.as_dict(), "l0_mm": self.l0_mm, **changes}
        return GantryParameters(**values)


def ideal_vector() -> FloatArray:
    """The parameter vector of a perfect gantry (zeros, and ones for the ball screws)."""
    return _IDEAL_VECTOR.copy()


def _as_raw(raw_mm: ArrayLike, name: str = "raw_mm") -> FloatArray:
    try:
        r = np.asarray(raw_mm, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError(f"{name} must be numeric (mm)") from exc
    if r.ndim == 0 or r.shape[-1] != 3:
        raise GeometryError(f"{name} must have shape (..., 3) (x, y, z in mm), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise GeometryError(f"{name} contains a non-finite value (NaN or inf)")
    return r


def _as_params(params_vec: ArrayLike) -> FloatArray:
    try:
        p = np.asarray(params_vec, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise GeometryError("params_vec must be numeric") from exc
    if p.ndim == 0 or p.shape[-1] != N_PARAMETERS:
        raise GeometryError(f"params_vec must have shape (..., {N_PARAMETERS}), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise GeometryError("params_vec contains a non-finite value (NaN or inf)")
    _check_cosines(p[..., _CTY], p[..., _CTZ], "rail X2")
    _check_cosines(p[..., _CPX], p[..., _CPY], "the Z ram")
    return p


def _beam(
    x: FloatArray, p: FloatArray, l0_mm: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """X1' and the beam vector d = C2 - C1 (components) and its length l, for reading x."""
    cty, ctz = p[..., _CTY], p[..., _CTZ]
    ctx = np.sqrt(1.0 - cty * cty - ctz * ctz)  # eq. 1
    x1 = p[..., _KX1] * x
    x2 = p[..., _KX2] * x
    dx = p[..., _HX] + x2 * ctx - x1
    dy = l0_mm + p[..., _HY] + x2 * cty
    dz = p[..., _HZ] + x2 * ctz
    length = np.sqrt(dx * dx + dy * dy + dz * dz)  # eq. 2
    return x1, dx, dy, dz, length


def _forward(r: FloatArray, p: FloatArray, l0_mm: float) -> FloatArray:
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    x1, dx, dy, dz, length = _beam(x, p, l0_mm)
    f = (p[..., _KY] * y - p[..., _SY]) / length  # Y'/l
    zz = p[..., _KZ] * z
    cpx, cpy = p[..., _CPX], p[..., _CPY]
    cpz = np.sqrt(1.0 - cpx * cpx - cpy * cpy)  # eq. 6
    # B = C1 + (Y'/l)(C2 - C1) (eq. 3-5), then the tilted ram: p = B + Z' w - S_z e_z (eq. 7)
    out = np.stack(
        np.broadcast_arrays(
            x1 + f * dx + zz * cpx,
            f * dy + zz * cpy,
            f * dz + zz * cpz - p[..., _SZ],
        ),
        axis=-1,
    )
    return np.asarray(out, dtype=np.float64)


def compensate_array(raw_mm: ArrayLike, params_vec: ArrayLike, l0_mm: float = L0_MM) -> FloatArray:
    """Raw axis readings (..., 3) mm -> compensated cell coordinates, mm.

    ``params_vec`` has shape (..., 13) (or (13,)); its leading dimensions broadcast with those
    of ``raw_mm`` by numpy rules. For ``B`` parameter samples and ``N`` points pass
    ``raw_mm`` (N, 3) and ``params_vec[:, None, :]`` (B, 1, 13) to get (B, N, 3).
    """
    return _forward(_as_raw(raw_mm), _as_params(params_vec), float(l0_mm))


def compensate(raw_mm: ArrayLike, params: GantryParameters) -> FloatArray:
    """Raw axis readings (..., 3) mm -> compensated cell coordinates (..., 3) mm."""
    return _forward(_as_raw(raw_mm), params.as_vector(), params.l0_mm)


def jacobian_readings(raw_mm: ArrayLike, params: GantryParameters) -> FloatArray:
    """d(compensated point)/d(raw readings), shape (..., 3, 3); column j is d/d(reading j)."""
    return _jacobian(_as_raw(raw_mm), params)


def _jacobian(r: FloatArray, params: GantryParameters) -> FloatArray:
    p = params.as_vector()
    x, y = r[..., 0], r[..., 1]
    _, dx, dy, dz, length = _beam(x, p, params.l0_mm)
    d = np.stack([dx, dy, dz], axis=-1)
    yy = p[_KY] * y - p[_SY]
    u = params.x2_direction()
    g = p[_KX2] * u - np.array([p[_KX1], 0.0, 0.0])  # d(d)/dx
    ll = length[..., None]
    dd_dx = g / ll - d * (np.sum(d * g, axis=-1, keepdims=True) / ll**3)
    col_x = np.array([p[_KX1], 0.0, 0.0]) + yy[..., None] * dd_dx
    col_y = p[_KY] * d / ll
    col_z = np.broadcast_to(p[_KZ] * params.z_direction(), col_x.shape)
    return np.stack([col_x, col_y, col_z], axis=-1)


def uncompensate(
    cell_mm: ArrayLike, params: GantryParameters, tol_mm: float = 1e-12, max_iter: int = 50
) -> FloatArray:
    """Cell coordinates (..., 3) mm -> the raw readings that :func:`compensate` maps onto them.

    Vectorized Newton iteration with the analytic 3x3 Jacobian; the map is a small perturbation
    of the identity, so a few steps suffice. Converged when every point's residual is below
    ``tol_mm`` or below the floating-point floor of the forward model (64 ulp of the largest
    coordinate, ~3e-11 mm at 2000 mm), whichever is larger. Raises :class:`GeometryError` naming
    the worst residual if it does not converge within ``max_iter`` iterations.
    """
    target = _as_raw(cell_mm, "cell_mm")
    if not (math.isfinite(tol_mm) and tol_mm > 0.0):
        raise GeometryError(f"tol_mm must be finite and > 0, got {tol_mm!r}")
    floor = 64.0 * np.finfo(np.float64).eps * (1.0 + float(np.max(np.abs(target), initial=0.0)))
    tol = max(tol_mm, floor)
    # Start by undoing the scale and origin terms; the remaining map is near the identity.
    q = np.empty_like(target)
    q[..., 0] = target[..., 0] / params.k_x1
    q[..., 1] = (target[..., 1] + params.s_y_mm) / params.k_y
    q[..., 2] = (target[..., 2] + params.s_z_mm) / params.k_z
    worst = math.inf
    vec = params.as_vector()
    with np.errstate(all="ignore"):  # divergence is detected and reported below
        for it in range(max_iter + 1):
            diff = target - _forward(q, vec, params.l0_mm)
            err = np.max(np.abs(diff), axis=-1) if diff.size else np.zeros(diff.shape[:-1])
            worst = float(np.max(err, initial=0.0))
            if worst <= tol:
                return q
            if it == max_iter or not np.isfinite(worst):
                break
            try:
                step = np.linalg.solve(_jacobian(q, params), diff[..., None])[..., 0]
            except np.linalg.LinAlgError:
                break
            q = q + step
            if not np.all(np.isfinite(q)):
                break
    raise GeometryError(
        f"uncompensate did not converge within {max_iter} Newton iterations "
        f"(worst residual {worst:.3g} mm, tolerance {tol:.3g} mm): the point is outside the "
        "range the gantry model can reach with these parameters"
    )


def parameter_subset_indices(names: Sequence[str]) -> list[int]:
    """Indices of ``names`` in :data:`PARAMETER_NAMES`; :class:`GeometryError` on an unknown
    name."""
    unknown = [n for n in names if n not in PARAMETER_NAMES]
    if unknown:
        raise GeometryError(
            f"unknown gantry parameter(s) {unknown}; known: {', '.join(PARAMETER_NAMES)}"
        )
    return [PARAMETER_NAMES.index(n) for n in names]
