"""Truth deviations of the load on the simulated fixture, computed independently of cellctl:
the true part-frame points through a least-squares fit of P1..P4 onto design (scipy's
``Rotation.align_vectors``) and the lower-arm construction of tests/test_synthetic.py."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from drivers.sim.world import ARM_PLANE_Z_MM, DESIGN_POINTS_MM
from tests.test_synthetic import _circle_plane_crossing

FLANGES = ("P1", "P2", "P3", "P4")
ARMS = ("P5", "P6")
FEATURES = (*FLANGES, *ARMS)


def true_deviations(part_mm: Mapping[str, NDArray[np.float64]]) -> NDArray[np.float64]:
    """(6, 3) deviations (mm, design frame) an error-free measurement would report."""
    measured = np.array([part_mm[k] for k in FLANGES])
    design = np.array([DESIGN_POINTS_MM[k] for k in FLANGES])
    m_bar, d_bar = measured.mean(0), design.mean(0)
    rotation, _ = Rotation.align_vectors(design - d_bar, measured - m_bar)

    def to_design(p: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(rotation.apply(np.asarray(p) - m_bar) + d_bar)

    out = [to_design(part_mm[k]) - DESIGN_POINTS_MM[k] for k in FLANGES]
    for arm in ARMS:
        nominal = np.array(DESIGN_POINTS_MM[arm])
        p1, p2, p3 = (to_design(part_mm[f"{arm}.{i}"]) for i in (1, 2, 3))
        out.append(_circle_plane_crossing(p1, p2, p3, ARM_PLANE_Z_MM, nominal) - nominal)
    return np.array(out)
