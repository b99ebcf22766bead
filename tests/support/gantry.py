"""The model parameters that describe a simulated gantry's installation errors.

The simulator (drivers.sim.gantry_truth) states its errors as physical vectors; cellctl's model
uses their direction cosines. This mapping is the one place tests translate between the two.
"""

from __future__ import annotations

from cellctl.geometry.gantry_model import GantryParameters
from drivers.sim.gantry_truth import InstallationErrors


def params_of(e: InstallationErrors) -> GantryParameters:
    """The model parameters that describe the simulator's installation errors."""
    h, d2, r = e.x2_origin_offset_mm, e.x2_direction, e.z_direction
    return GantryParameters(
        h_x_mm=h[0],
        h_y_mm=h[1],
        h_z_mm=h[2],
        cos_theta_y=d2[1],
        cos_theta_z=d2[2],
        cos_psi_x=r[0],
        cos_psi_y=r[1],
        s_y_mm=e.s_y_mm,
        s_z_mm=e.s_z_mm,
        k_x1=e.k_x1,
        k_x2=e.k_x2,
        k_y=e.k_y,
        k_z=e.k_z,
        l0_mm=e.rail_spacing_mm,
    )
