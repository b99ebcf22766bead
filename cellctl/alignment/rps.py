"""Reference-point-system (RPS) fit: chosen coordinates of chosen points are locked.

The car industry aligns a part on its RPS points, e.g. 3-2-1: point A fixes x, y and z, point
B the two directions across the line A-B, point C the remaining one. For the paper's flange
(P1-P2 along y) that is ``{0: "xyz", 1: "xz", 2: "z"}``; locking P2 in y instead would ask the
part for the design distance P1-P2, which a real part does not have exactly (Table 4's P1-P2
is 635.83 mm against 636 mm, so ``{0: "xyz", 1: "yz", 2: "z"}`` has no solution there).

The locked coordinates of the transformed measured points equal the design coordinates
exactly (design frame, mm); all other coordinates are the deviations. The locks must determine
the pose (their Jacobian must have rank 6); then no freedom is left for a least-squares part,
and "locked exactly, the rest least squares" reduces to solving the lock equations. They are
solved with scipy's ``least_squares`` (Levenberg-Marquardt, exact Jacobian) over the six local
pose parameters of :mod:`cellctl.alignment.pose`, started from the Kabsch pose so that of
several solutions the one nearest the least-squares fit is found. More than six locked
coordinates are overdetermined and, with real data, contradict each other: that is refused
(FitError) rather than silently turned into a compromise.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from cellctl.alignment.kabsch import fit_kabsch
from cellctl.alignment.pose import LocalPose, validate_fit_inputs
from cellctl.alignment.result import FitResult
from cellctl.errors import FitError

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_AXES = "xyz"
# Relative singular-value threshold of the lock Jacobian (columns in mm per mm, see pose.py).
_RANK_TOL = 1e-9


def _lock_mask(locks: Mapping[int, str], n_points: int) -> BoolArray:
    if not isinstance(locks, Mapping) or not locks:
        raise FitError(f"locks must be a non-empty mapping point index -> axes, got {locks!r}")
    mask = np.zeros((n_points, 3), dtype=bool)
    for index, axes in locks.items():
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise FitError(f"lock key must be a point index (int), got {index!r}")
        if not 0 <= int(index) < n_points:
            raise FitError(f"lock point index {index} out of range for {n_points} points")
        if not isinstance(axes, str) or not axes:
            raise FitError(f"locked axes of point {index} must be a string like 'yz', got {axes!r}")
        for axis in axes.lower():
            if axis not in _AXES:
                raise FitError(f"locked axes of point {index}: unknown axis {axis!r} in {axes!r}")
            if mask[int(index), _AXES.index(axis)]:
                raise FitError(f"locked axes of point {index}: axis {axis!r} repeated in {axes!r}")
            mask[int(index), _AXES.index(axis)] = True
    return mask


def _describe(mask: BoolArray) -> str:
    return ", ".join(
        f"{i}: {''.join(a for a, on in zip(_AXES, row, strict=True) if on)}"
        for i, row in enumerate(mask)
        if row.any()
    )


def fit_rps(
    measured_mm: ArrayLike,
    design_mm: ArrayLike,
    locks: Mapping[int, str],
    *,
    tol_mm: float = 1e-6,
) -> FitResult:
    """Pose measured -> design (mm) with the locked coordinates matched exactly.

    ``locks``: point index -> axes, e.g. ``{0: "xyz", 1: "xz", 2: "z"}``. FitError if a lock
    is malformed, if the locks do not determine the pose (rank of their Jacobian < 6), or if
    they contradict each other (a locked coordinate misses by more than ``tol_mm`` after the
    fit).
    """
    measured, design = validate_fit_inputs(measured_mm, design_mm)
    if not (np.isfinite(tol_mm) and tol_mm > 0.0):
        raise FitError(f"tol_mm must be finite and > 0, got {tol_mm!r}")
    mask = _lock_mask(locks, measured.shape[0])
    start = fit_kabsch(measured, design)
    pose = LocalPose.around(start.transform, design)
    based = start.transform.apply(measured)
    x0 = np.zeros(6)

    jac0 = pose.jacobian(based, x0)[mask]
    sv = np.linalg.svd(jac0, compute_uv=False)
    rank = int(np.count_nonzero(sv > _RANK_TOL * sv[0])) if sv.size else 0
    if rank < 6:
        raise FitError(
            f"the locks {{{_describe(mask)}}} fix only {rank} of the 6 pose degrees of freedom "
            f"({int(mask.sum())} locked coordinates, constraint Jacobian rank {rank}); lock "
            f"e.g. 3-2-1: {{0: 'xyz', 1: 'xz', 2: 'z'}} with point 1 locked across the line 0-1"
        )

    def locked_residuals(x: FloatArray) -> FloatArray:
        return (pose.moved(based, x) - design)[mask]

    # Rank 6 means the locks alone pin the pose (locally): solve them, Gauss-Newton style,
    # from the Kabsch pose, which selects the solution nearest the least-squares fit. With more
    # than six locks this is their least-squares compromise, accepted only if it is exact.
    res = least_squares(
        locked_residuals,
        x0,
        jac=lambda x: pose.jacobian(based, x)[mask],
        method="lm",
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    x = np.asarray(res.x, dtype=np.float64)
    miss = np.abs(locked_residuals(x))
    if not np.isfinite(miss).all() or miss.max() > tol_mm:
        worst = np.argwhere(mask)[int(np.nanargmax(miss))]
        hint = (
            "more than six locked coordinates can only all hold for a perfect part"
            if mask.sum() > 6
            else "no rigid pose satisfies them; a point locked along the line to another locked "
            "point asks for a distance the part may not have (lock the directions across it)"
        )
        raise FitError(
            f"the locks {{{_describe(mask)}}} contradict each other for these points: after "
            f"the fit point {worst[0]} {_AXES[worst[1]]} still misses its design value by "
            f"{float(np.nanmax(miss)):.6g} mm (tolerance {tol_mm:g} mm); {hint}"
        )
    return FitResult.from_transform(
        "rps",
        pose.transform(x),
        measured,
        design,
        iterations=int(res.nfev),
        converged=bool(res.success),
    )
