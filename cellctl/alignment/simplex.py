"""The paper's fit: Nelder-Mead simplex search over six pose parameters (sec. 5.1, eq. 8-9).

The search starts at the initial measurement frame (:mod:`cellctl.alignment.initial_frame`)
and refines the pose with scipy's Nelder-Mead, whose first simplex is the regular simplex of
eq. 8-9 around the start. Parameters and their mm scaling: :mod:`cellctl.alignment.pose`.

Objective: the sum of squared point distances. The paper says "sum of the deviations"; the
issue measured that only the sum of squares reproduces Table 5 (to 0.002 mm), while the sum of
plain distances (0.08 mm off) or the largest distance (0.26 mm off) do not. With this objective
the optimum is the least-squares pose, i.e. the same as :func:`fit_kabsch` (to ~1e-7 mm, the
rounding floor of a derivative-free search on this objective); the search is kept because it
is the paper's method and the bench compares it with the closed form.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from cellctl.alignment.initial_frame import initial_frame_transform
from cellctl.alignment.pose import LocalPose, validate_fit_inputs
from cellctl.alignment.result import FitResult
from cellctl.errors import FitError
from cellctl.geometry.transforms import RigidTransform

FloatArray = NDArray[np.float64]


def regular_simplex(x0: ArrayLike, size: float) -> FloatArray:
    """Vertices (n+1, n) of a regular simplex with edge length ``size`` based at ``x0`` (n,).

    Eq. 8-9 (Spendley, Hext and Himsworth): X_0 = x0 and, for i = 1..n,
    X_i = X_0 + p u_i + sum_{j != i} q u_j with
    p = a / (n sqrt 2) (sqrt(n+1) + n - 1) and q = a / (n sqrt 2) (sqrt(n+1) - 1).
    The printed "a/n sqrt 2" is read as a / (n sqrt 2); with that reading every edge has
    length a (|X_i - X_j| = sqrt 2 (p - q) = a and |X_i - X_0|^2 = p^2 + (n-1) q^2 = a^2).
    """
    try:
        base = np.array(x0, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FitError(f"x0 must be numeric, got {x0!r:.80}") from exc
    if base.ndim != 1 or base.size == 0 or not np.isfinite(base).all():
        raise FitError(f"x0 must be a finite, non-empty 1-D vector, got shape {base.shape}")
    a = float(size)
    if not (np.isfinite(a) and a > 0.0):
        raise FitError(f"simplex size must be finite and > 0, got {size!r}")
    n = base.size
    root = np.sqrt(n + 1.0)
    p = a / (n * np.sqrt(2.0)) * (root + n - 1.0)
    q = a / (n * np.sqrt(2.0)) * (root - 1.0)
    steps = np.full((n, n), q)
    np.fill_diagonal(steps, p)
    return np.vstack([base, base + steps])


def _sum_of_squares_objective(
    q_c: FloatArray, d_c: FloatArray, length_mm: float
) -> Callable[[FloatArray], float]:
    """f(x) = sum_i |R(x[:3]/L) q_i + x[3:] - d_i|^2 (mm^2) for the few points of a part.

    Nelder-Mead calls this a few hundred times per fit, on 4 points: numpy's per-call overhead
    (and scipy's Rotation) would dominate, so the rotation (Rodrigues' formula) and the sum are
    written on Python floats. It is the same residual form as ``LocalPose.moved`` (no expanded
    closed form, whose cancellation of ~1e6 mm^2 terms would cost the ~1e-7 mm agreement with
    Kabsch); ``tests/unit/test_alignment.py`` checks it against the numpy form.
    """
    pairs = list(zip(q_c.tolist(), d_c.tolist(), strict=True))
    inv_l = 1.0 / length_mm

    def objective(x: FloatArray) -> float:
        a, b, c, tx, ty, tz = x.tolist()
        a, b, c = a * inv_l, b * inv_l, c * inv_l
        th2 = a * a + b * b + c * c
        if th2 < 1e-8:
            # Series of sin(t)/t and (1 - cos t)/t^2; truncation error below 1e-18.
            s, cc = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
        else:
            th = math.sqrt(th2)
            s, cc = math.sin(th) / th, (1.0 - math.cos(th)) / th2
        r00, r11, r22 = (
            1.0 - cc * (b * b + c * c),
            1.0 - cc * (a * a + c * c),
            1.0 - cc * (a * a + b * b),
        )
        r01, r10 = cc * a * b - s * c, cc * a * b + s * c
        r02, r20 = cc * a * c + s * b, cc * a * c - s * b
        r12, r21 = cc * b * c - s * a, cc * b * c + s * a
        total = 0.0
        for (px, py, pz), (ex, ey, ez) in pairs:
            u = r00 * px + r01 * py + r02 * pz + tx - ex
            v = r10 * px + r11 * py + r12 * pz + ty - ey
            w = r20 * px + r21 * py + r22 * pz + tz - ez
            total += u * u + v * v + w * w
        return total

    return objective


def fit_simplex(
    measured_mm: ArrayLike,
    design_mm: ArrayLike,
    *,
    size_mm: float = 1.0,
    xatol: float = 1e-7,
    fatol: float = 1e-12,
    maxiter: int = 20000,
    initial: RigidTransform | None = None,
    restarts: int = 0,
) -> FitResult:
    """Least-squares pose measured -> design (mm) by Nelder-Mead from the paper's start.

    ``size_mm``: edge of the initial regular simplex in parameter units (mm of translation,
    mm of arc at the points' radius of gyration for rotation; see
    :mod:`cellctl.alignment.pose`). ``xatol`` (mm) and ``fatol`` (mm^2) are scipy's
    Nelder-Mead stopping tolerances, ``maxiter`` its iteration limit.
    ``initial``: start pose; by default the initial frame of sec. 5.1 when exactly four points
    (P1..P4) are given, otherwise the pure translation that aligns the centroids.
    ``restarts``: re-run the search from its result with a fresh simplex of the same size (the
    usual guard against a collapsed simplex); off by default because on the paper's data and
    random tests a single run already reaches the least-squares optimum to ~1e-7 mm, the
    rounding floor of the objective. ``iterations`` sums all runs.
    """
    measured, design = validate_fit_inputs(measured_mm, design_mm)
    for label, value in (("size_mm", size_mm), ("xatol", xatol), ("fatol", fatol)):
        if not (np.isfinite(value) and value > 0.0):
            raise FitError(f"{label} must be finite and > 0, got {value!r}")
    if int(maxiter) < 1 or int(restarts) < 0:
        raise FitError(f"maxiter must be >= 1 and restarts >= 0, got {maxiter!r}, {restarts!r}")
    if initial is None:
        if measured.shape[0] == 4:
            initial = initial_frame_transform(measured, design)
        else:
            initial = RigidTransform(np.eye(3), design.mean(axis=0) - measured.mean(axis=0))
    pose = LocalPose.around(initial, design)
    # Residual r = R (q - c) + tau - (d - c): both sides centred once, outside the hot loop.
    q_c = initial.apply(measured) - pose.center_mm
    d_c = design - pose.center_mm

    objective = _sum_of_squares_objective(q_c, d_c, pose.length_mm)

    options = {"xatol": xatol, "fatol": fatol, "maxiter": int(maxiter), "maxfev": 10 * int(maxiter)}
    x = np.zeros(6)
    iterations = 0
    converged = False
    for _ in range(1 + int(restarts)):
        res = minimize(
            objective,
            x,
            method="Nelder-Mead",
            options={**options, "initial_simplex": regular_simplex(x, size_mm)},
        )
        x = np.asarray(res.x, dtype=np.float64)
        iterations += int(res.nit)
        converged = bool(res.success)
        if not converged:
            break
    return FitResult.from_transform(
        "simplex", pose.transform(x), measured, design, iterations=iterations, converged=converged
    )
