"""Minimax (Chebyshev) rigid fit: the pose that minimizes the largest point distance.

max_i |T(m_i) - d_i| is not differentiable where two distances tie, which is exactly where its
minimum lies. The epigraph form is smooth: minimize s subject to s >= |T(m_i) - d_i|^2 for all
i (squared, so each constraint is smooth even at zero distance), solved with scipy's SLSQP over
the six local pose parameters of :mod:`cellctl.alignment.pose` plus s, started from the
least-squares (Kabsch) pose and its largest squared distance, which is feasible. If SLSQP
fails or ends worse than its start the Kabsch pose is returned with ``converged=False``, so
the result's ``max_mm`` never exceeds Kabsch's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from cellctl.alignment.kabsch import fit_kabsch
from cellctl.alignment.pose import LocalPose, validate_fit_inputs
from cellctl.alignment.result import FitResult

FloatArray = NDArray[np.float64]

_OBJECTIVE_GRAD = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def fit_minimax(
    measured_mm: ArrayLike, design_mm: ArrayLike, *, ftol: float = 1e-10, maxiter: int = 200
) -> FitResult:
    """Pose measured -> design (mm) minimizing the largest point distance.

    ``ftol`` and ``maxiter`` go to SLSQP (its objective is the squared max distance, mm^2;
    with the exact constraint Jacobian it converges in ~10 iterations on the paper data).
    FitError on the same bad inputs as :func:`fit_kabsch`.
    """
    measured, design = validate_fit_inputs(measured_mm, design_mm)
    start = fit_kabsch(measured, design)
    pose = LocalPose.around(start.transform, design)
    based = start.transform.apply(measured)
    q_c = based - pose.center_mm
    d_c = design - pose.center_mm

    def squared_distances(x: FloatArray) -> FloatArray:
        r = q_c @ pose.rotation(x).T + (x[3:] - d_c)
        return np.asarray(np.einsum("ij,ij->i", r, r))

    def slack(y: FloatArray) -> FloatArray:
        return y[6] - squared_distances(y[:6])

    def slack_jac(y: FloatArray) -> FloatArray:
        x = y[:6]
        r = q_c @ pose.rotation(x).T + (x[3:] - d_c)
        jac = np.empty((r.shape[0], 7))
        jac[:, :6] = -2.0 * np.einsum("ni,nij->nj", r, pose.jacobian(based, x))
        jac[:, 6] = 1.0
        return jac

    y0 = np.append(np.zeros(6), start.max_mm**2)
    res = minimize(
        lambda y: float(y[6]),
        y0,
        jac=lambda y: _OBJECTIVE_GRAD,
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": slack, "jac": slack_jac}],
        options={"ftol": ftol, "maxiter": int(maxiter)},
    )
    result = FitResult.from_transform(
        "minimax",
        pose.transform(np.asarray(res.x[:6], dtype=np.float64)),
        measured,
        design,
        iterations=int(res.nit),
        converged=bool(res.success),
    )
    if not np.isfinite(result.max_mm) or result.max_mm > start.max_mm:
        return FitResult.from_transform(
            "minimax",
            start.transform,
            measured,
            design,
            iterations=int(res.nit),
            converged=False,
        )
    return result
