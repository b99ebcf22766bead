"""The gantry installation-error model: identity, paper angles, broadcasting, inverse.

Truth for the forward model is drivers/sim/gantry_truth.py (written from the mechanics, not from
cellctl's equations): with the same installation errors both must give the same points.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cellctl.errors import GeometryError
from cellctl.geometry.gantry_model import (
    L0_MM,
    N_PARAMETERS,
    PARAMETER_NAMES,
    GantryParameters,
    compensate,
    compensate_array,
    jacobian_readings,
    uncompensate,
)
from drivers.sim.gantry_truth import InstallationErrors, VirtualGantry
from tests.support.gantry import params_of

PAPER = Path(__file__).resolve().parents[2] / "cellctl" / "data" / "paper"
LOW = np.array([0.0, 0.0, -600.0])
HIGH = np.array([2000.0, 1500.0, 600.0])


def table3() -> dict[str, list[float]]:
    with (PAPER / "table3_parameters.csv").open() as f:
        rows = {r["parameter"]: r for r in csv.DictReader(f)}
    out = {k: [float(rows[k][a]) for a in "xyz" if rows[k][a]] for k in rows}
    out["ball_screw_printed_order"].append(
        float(rows["ball_screw_printed_order"]["note"].split()[0])
    )
    return out


def paper_params() -> GantryParameters:
    t = table3()
    return GantryParameters.from_paper_angles(
        t["h_mm"],
        t["theta_deg"][:2],
        t["psi_deg"][:2],
        t["s_mm"][0],
        t["s_mm"][1],
        t["ball_screw_printed_order"],
    )


def test_ideal_is_identity() -> None:
    rng = np.random.default_rng(0)
    raw = rng.uniform(LOW, HIGH, size=(200, 3))
    ideal = GantryParameters.ideal()
    assert (
        np.array_equal(compensate(raw, ideal), raw)
        or np.abs(compensate(raw, ideal) - raw).max() < 1e-12
    )
    assert np.abs(uncompensate(raw, ideal) - raw).max() < 1e-12
    assert ideal.as_vector().shape == (N_PARAMETERS,)


@pytest.mark.parametrize("seed", range(8))
def test_forward_matches_independent_simulator(seed: int) -> None:
    rng = np.random.default_rng(seed)
    errors = InstallationErrors.random(rng)
    truth = VirtualGantry(errors)
    raw = rng.uniform(LOW, HIGH, size=(300, 3))
    diff = compensate(raw, params_of(errors)) - truth.tool_point_mm(raw)
    assert np.abs(diff).max() < 1e-9


def test_forward_matches_simulator_with_paper_table3() -> None:
    """The simulator normalizes all three printed cosines, we derive theta_z / psi_z from
    eq. 1 / eq. 6: the printed rounding (4e-6 deg) leaves a few 1e-5 mm over the volume."""
    truth = VirtualGantry(InstallationErrors.paper_table3())
    with (PAPER / "table4_raw.csv").open() as f:
        raw = np.array([[float(r[a]) for a in "xyz"] for r in csv.DictReader(f)])
    assert np.abs(compensate(raw, paper_params()) - truth.tool_point_mm(raw)).max() < 1e-4


def test_paper_angles_and_eq1_eq6_consistency() -> None:
    """The printed theta_z and psi_z agree with eq. 1 and eq. 6 to the printed rounding."""
    t = table3()
    p = paper_params()
    ang = p.angles_deg()
    assert ang["theta_x"] == pytest.approx(t["theta_deg"][0], abs=1e-9)
    assert ang["theta_y"] == pytest.approx(t["theta_deg"][1], abs=1e-9)
    assert ang["psi_x"] == pytest.approx(t["psi_deg"][0], abs=1e-9)
    assert ang["psi_y"] == pytest.approx(t["psi_deg"][1], abs=1e-9)
    # Printed to 6 decimals: theta_z differs by ~4e-6 deg, psi_z by ~1e-6 deg.
    assert abs(ang["theta_z"] - t["theta_deg"][2]) < 1e-5
    assert abs(ang["psi_z"] - t["psi_deg"][2]) < 5e-6
    assert np.linalg.norm(p.x2_direction()) == pytest.approx(1.0, abs=1e-15)
    assert np.linalg.norm(p.z_direction()) == pytest.approx(1.0, abs=1e-15)
    assert (p.k_x1, p.k_x2, p.k_y, p.k_z) == tuple(t["ball_screw_printed_order"])


def test_vector_round_trip_and_mapping() -> None:
    p = paper_params()
    assert GantryParameters.from_vector(p.as_vector()) == p
    assert GantryParameters.from_mapping(p.as_dict()) == p
    assert tuple(p.as_dict()) == PARAMETER_NAMES
    assert p.replace(s_z_mm=1.0).s_z_mm == 1.0
    with pytest.raises(GeometryError, match="missing"):
        GantryParameters.from_mapping({"h_x_mm": 0.0})
    with pytest.raises(GeometryError, match="unknown"):
        p.replace(bogus=1.0)


def test_eq2_to_eq5_as_printed_for_the_beam() -> None:
    """Without the Z ram terms, the model is the paper's eq. 2-5 written per coordinate."""
    p = paper_params().replace(cos_psi_x=0.0, cos_psi_y=0.0, s_z_mm=0.0, k_z=1.0)
    raw = np.array([[1187.967, 386.976, 0.0], [127.962, 1199.003, 0.0]])
    x1, x2 = p.k_x1 * raw[:, 0], p.k_x2 * raw[:, 0]
    yy = p.k_y * raw[:, 1] - p.s_y_mm
    u = p.x2_direction()
    length = np.sqrt(
        (p.h_x_mm + x2 * u[0] - x1) ** 2
        + (L0_MM + p.h_y_mm + x2 * u[1]) ** 2
        + (p.h_z_mm + x2 * u[2]) ** 2
    )
    x = ((p.h_x_mm + x2 * u[0]) * yy + x1 * (length - yy)) / length
    y = (L0_MM + p.h_y_mm + x2 * u[1]) * yy / length
    z = (p.h_z_mm + x2 * u[2]) * yy / length
    assert np.abs(compensate(raw, p) - np.column_stack([x, y, z])).max() < 1e-9


def test_compensate_array_broadcasts_parameter_batches() -> None:
    rng = np.random.default_rng(1)
    raw = rng.uniform(LOW, HIGH, size=(10, 3))
    base = params_of(InstallationErrors.random(rng))
    batch = base.as_vector() + rng.normal(0.0, 1e-6, size=(7, N_PARAMETERS))
    out = compensate_array(raw, batch[:, None, :])
    assert out.shape == (7, 10, 3)
    for b in (0, 3, 6):
        assert (
            np.abs(out[b] - compensate(raw, GantryParameters.from_vector(batch[b]))).max() < 1e-12
        )
    # (13,) and (N, 13) forms broadcast too
    assert compensate_array(raw, base.as_vector()).shape == (10, 3)
    assert compensate_array(raw, np.tile(base.as_vector(), (10, 1))).shape == (10, 3)


def test_jacobian_matches_simulator_jacobian() -> None:
    rng = np.random.default_rng(3)
    errors = InstallationErrors.random(rng)
    raw = rng.uniform(LOW, HIGH, size=(50, 3))
    ours = jacobian_readings(raw, params_of(errors))
    theirs = VirtualGantry(errors).jacobian(raw)
    assert np.abs(ours - theirs).max() < 1e-12


realistic_seeds = st.integers(min_value=0, max_value=2**32 - 1)
coords = st.tuples(st.floats(0.0, 2000.0), st.floats(0.0, 1500.0), st.floats(-600.0, 600.0))


@settings(max_examples=200, deadline=None)
@given(seed=realistic_seeds, point=coords, scale=st.floats(0.0, 3.0))
def test_uncompensate_round_trip(
    seed: int, point: tuple[float, float, float], scale: float
) -> None:
    params = params_of(InstallationErrors.random(np.random.default_rng(seed), scale=scale))
    raw = np.array([point])
    back = uncompensate(compensate(raw, params), params)
    assert np.abs(back - raw).max() < 1e-9
    cell = np.array([point])
    assert np.abs(compensate(uncompensate(cell, params), params) - cell).max() < 1e-9


def test_uncompensate_vectorized_batch_shapes() -> None:
    rng = np.random.default_rng(4)
    params = paper_params()
    raw = rng.uniform(LOW, HIGH, size=(4, 25, 3))
    back = uncompensate(compensate(raw, params), params)
    assert back.shape == raw.shape
    assert np.abs(back - raw).max() < 1e-9
    # agrees with the simulator's own inverse
    errors = InstallationErrors.random(rng)
    cell = rng.uniform(LOW, HIGH, size=(30, 3))
    theirs = VirtualGantry(errors).readings_for_point_mm(cell)
    assert np.abs(uncompensate(cell, params_of(errors)) - theirs).max() < 1e-9


def test_uncompensate_reports_non_convergence() -> None:
    params = paper_params()
    with pytest.raises(GeometryError, match="did not converge"):
        uncompensate(np.array([[1000.0, 500.0, 100.0]]), params, max_iter=0)
    # a point the beam cannot reach: readings would have to pass through the beam singularity
    with pytest.raises(GeometryError, match=r"did not converge"):
        uncompensate(np.array([[1e300, 1e300, 1e300]]), params)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"cos_theta_y": 0.8, "cos_theta_z": 0.8}, "rail X2"),
        ({"cos_psi_x": 1.0}, "Z ram"),
        ({"k_y": 2.0}, "k_y"),
        ({"h_x_mm": math.nan}, "h_x_mm must be finite"),
        ({"l0_mm": -1.0}, "l0_mm"),
        ({"s_y_mm": "abc"}, "s_y_mm must be a number"),
    ],
)
def test_invalid_parameters_are_refused(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(GeometryError, match=message):
        GantryParameters(**kwargs)  # type: ignore[arg-type]


def test_bad_inputs_are_refused() -> None:
    p = GantryParameters.ideal()
    with pytest.raises(GeometryError, match="shape"):
        compensate(np.zeros((3, 2)), p)
    with pytest.raises(GeometryError, match="non-finite"):
        compensate(np.array([[0.0, math.nan, 0.0]]), p)
    with pytest.raises(GeometryError, match=r"\(\.\.\., 13\)"):
        compensate_array(np.zeros((2, 3)), np.zeros(12))
    bad = p.as_vector()
    bad[5] = 0.9
    bad[6] = 0.9
    with pytest.raises(GeometryError, match="Z ram"):
        compensate_array(np.zeros((2, 3)), bad)
    with pytest.raises(GeometryError, match="theta_x, theta_y"):
        GantryParameters.from_paper_angles([0, 0, 0], [10.0, 10.0], [90, 90], 0, 0, [1] * 4)
