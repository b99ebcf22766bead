"""The paper's initial measurement frame (sec. 5.1, eq. 10-13 and 18-19).

From the four flange points P1..P4 (rows 0..3): P12 and P34 are the midpoints of P1-P2 and
P3-P4; the origin divides the segment P12 -> P34 in the ratio 438:622 (|O P12| : |O P34|,
which puts the design frame's origin at x = 0 for the paper's Table 1, where P12 has x = 438
and P34 x = -622); the x axis points along P34 -> P12, the y axis along P2 -> P1 made
orthogonal to x, and z = x cross y. The same frame is built on the design points, and the
transform maps measured frame coordinates onto design frame coordinates:
``T = design_frame o measured_frame^-1`` (the paper's T_d^-1 R_d R_m T_m of eq. 18-19).
For a perfect part (measured = rigid motion of design) T undoes the motion exactly.

Interpretation: the paper states only the origin rule and that each axis is a unit vector
(direction cosines); the axis construction above is ours.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.errors import FitError
from cellctl.geometry.transforms import RigidTransform, validate_points

FloatArray = NDArray[np.float64]

# Sine of the angle between P2 -> P1 and the x axis below which y is undefined.
_PARALLEL_TOL = 1e-9


def _frame(points: FloatArray, ratio: tuple[float, float], name: str) -> RigidTransform:
    """Frame -> world transform (columns = axes, translation = origin) of four points."""
    p12 = 0.5 * (points[0] + points[1])
    p34 = 0.5 * (points[2] + points[3])
    r12, r34 = ratio
    origin = (r34 * p12 + r12 * p34) / (r12 + r34)
    x_axis = p12 - p34
    x_len = float(np.linalg.norm(x_axis))
    if x_len == 0.0:
        raise FitError(f"{name}: the midpoints of P1-P2 and P3-P4 coincide, no x axis")
    x_axis /= x_len
    y_raw = points[0] - points[1]
    y_len = float(np.linalg.norm(y_raw))
    y_axis = y_raw - (y_raw @ x_axis) * x_axis
    y_perp = float(np.linalg.norm(y_axis))
    if y_len == 0.0 or y_perp < _PARALLEL_TOL * y_len:
        raise FitError(f"{name}: P2 -> P1 is parallel to P34 -> P12 (or P1 = P2), no y axis")
    y_axis /= y_perp
    z_axis = np.cross(x_axis, y_axis)
    return RigidTransform(np.column_stack([x_axis, y_axis, z_axis]), origin)


def initial_frame_transform(
    measured_mm: ArrayLike,
    design_mm: ArrayLike,
    ratio: tuple[float, float] = (438.0, 622.0),
) -> RigidTransform:
    """Measured -> design transform from the P1..P4 frames (mm); see the module docstring.

    ``measured_mm`` and ``design_mm`` are (4, 3), rows P1, P2, P3, P4. ``ratio`` =
    (|O P12|, |O P34|), both > 0. FitError on bad shapes, NaN or a degenerate frame.
    """
    measured = validate_points(measured_mm, "measured_mm", 4, error=FitError)
    design = validate_points(design_mm, "design_mm", 4, error=FitError)
    if measured.shape != (4, 3) or design.shape != (4, 3):
        raise FitError(
            f"the initial frame needs exactly the four points P1..P4: got measured "
            f"{measured.shape}, design {design.shape}"
        )
    r = tuple(float(v) for v in ratio)
    if len(r) != 2 or not all(np.isfinite(v) and v > 0.0 for v in r):
        raise FitError(f"ratio must be two positive finite numbers, got {ratio!r}")
    ratio2 = (r[0], r[1])
    measured_frame = _frame(measured, ratio2, "measured_mm")
    design_frame = _frame(design, ratio2, "design_mm")
    return design_frame.compose(measured_frame.inverse())
