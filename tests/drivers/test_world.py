"""The virtual world's truth: gantry mechanics, part deviations, lower-arm arcs, placement.

Expectations come from the paper's tables (read from the CSV files) or from small independent
computations in this file (circumcircle, Kabsch fit), never from the code under test.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from drivers.sim.gantry_truth import GantryTruthError, InstallationErrors, VirtualGantry
from drivers.sim.world import (
    ARM_PLANE_Z_MM,
    ARM_RADIUS_MM,
    MEASURED_IDS,
    CalibrationArtifact,
    GoldenSample,
    Placement,
    VirtualPart,
    World,
    WorldError,
)

PAPER = Path(__file__).resolve().parents[2] / "cellctl" / "data" / "paper"


def _table(name: str) -> dict[str, NDArray[np.float64]]:
    with (PAPER / name).open() as fh:
        rows = list(csv.reader(fh))
    return {r[0]: np.array([float(v) for v in r[1:4]]) for r in rows[1:]}


def _circle(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Circumcircle of three 3-D points: centre, unit normal, radius (barycentric formula)."""
    a, b, c = p
    u, v = b - a, c - a
    w = np.cross(u, v)
    centre = a + (np.dot(v, v) * np.cross(w, u) + np.dot(u, u) * np.cross(v, w)) / (
        2.0 * np.dot(w, w)
    )
    return centre, w / np.linalg.norm(w), float(np.linalg.norm(a - centre))


def _circle_cut_z(
    p: NDArray[np.float64], z0: float, near: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The point of the circle through ``p`` on the plane z = z0 nearest to ``near``."""
    centre, n, r = _circle(p)
    e1 = (p[0] - centre) / r
    e2 = np.cross(n, e1)
    # centre_z + r (cos t e1_z + sin t e2_z) = z0
    amp = np.hypot(e1[2], e2[2])
    phase = np.arctan2(e2[2], e1[2])
    base = np.arccos((z0 - centre[2]) / (r * amp))
    cands = [centre + r * (np.cos(t) * e1 + np.sin(t) * e2) for t in (phase + base, phase - base)]
    return min(cands, key=lambda q: float(np.linalg.norm(q - near)))


# ------------------------------------------------------------------------------ gantry truth


readings_st = st.tuples(
    st.floats(-100.0, 1800.0), st.floats(-100.0, 2300.0), st.floats(-200.0, 800.0)
)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), q=readings_st, scale=st.floats(0.0, 3.0))
def test_tool_point_and_readings_round_trip(
    seed: int, q: tuple[float, float, float], scale: float
) -> None:
    g = VirtualGantry(InstallationErrors.random(np.random.default_rng(seed), scale=scale))
    readings = np.array(q)
    back = g.readings_for_point_mm(g.tool_point_mm(readings))
    assert np.max(np.abs(back - readings)) < 1e-9


def test_round_trip_vectorized_shapes() -> None:
    g = VirtualGantry(InstallationErrors.random(np.random.default_rng(5)))
    q = np.random.default_rng(6).uniform(0.0, 1500.0, size=(4, 7, 3))
    p = g.tool_point_mm(q)
    assert p.shape == q.shape
    np.testing.assert_allclose(g.readings_for_point_mm(p), q, atol=1e-9, rtol=0)


def test_perfect_gantry_reads_true_coordinates() -> None:
    g = VirtualGantry(InstallationErrors.none())
    pts = np.random.default_rng(1).uniform(-50.0, 2000.0, size=(50, 3))
    np.testing.assert_allclose(g.tool_point_mm(pts), pts, atol=1e-12, rtol=0)
    np.testing.assert_allclose(g.readings_for_point_mm(pts), pts, atol=1e-12, rtol=0)


def test_scale_zero_is_a_perfect_gantry() -> None:
    e = InstallationErrors.random(np.random.default_rng(2), scale=0.0)
    pts = np.random.default_rng(3).uniform(0.0, 1500.0, size=(10, 3))
    np.testing.assert_allclose(VirtualGantry(e).tool_point_mm(pts), pts, atol=1e-12, rtol=0)


def test_mechanics_carriages_beam_and_ram() -> None:
    """Geometric facts of the mechanism, checked directly on the carriage points."""
    e = InstallationErrors.random(np.random.default_rng(11))
    g = VirtualGantry(e)
    q = np.array([[700.0, 900.0, 300.0], [0.0, 0.0, 0.0], [1400.0, 2000.0, -100.0]])
    pts = g.carriage_points_mm(q)
    a, b, c, p = pts["x1_carriage"], pts["x2_carriage"], pts["y_carriage"], pts["tool"]
    # X1 carriage on the x axis, at k_x1 * x
    np.testing.assert_allclose(a, np.column_stack([e.k_x1 * q[:, 0], 0 * q[:, 0], 0 * q[:, 0]]))
    # X2 carriage on its own rail: offset from its origin along its direction by k_x2 * x
    origin2 = np.array([0.0, e.rail_spacing_mm, 0.0]) + e.x2_origin_offset_mm
    np.testing.assert_allclose(b - origin2, np.outer(e.k_x2 * q[:, 0], e.x2_direction), atol=1e-9)
    # Y carriage on the straight beam A-B, at signed distance k_y*y - s_y from A
    beam = (b - a) / np.linalg.norm(b - a, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(np.cross(c - a, beam), axis=1), 0.0, atol=1e-9)
    np.testing.assert_allclose(
        np.sum((c - a) * beam, axis=1), e.k_y * q[:, 1] - e.s_y_mm, atol=1e-9
    )
    # tool point: along the ram from C, ram zero s_z below
    np.testing.assert_allclose(
        p + e.s_z_mm * np.array([0, 0, 1.0]) - c,
        np.outer(e.k_z * q[:, 2], e.z_direction),
        atol=1e-9,
    )


def test_random_errors_have_realistic_magnitudes() -> None:
    for seed in range(200):
        e = InstallationErrors.random(np.random.default_rng(seed))
        assert np.all(np.abs(e.x2_origin_offset_mm) <= 2.5)
        assert np.degrees(np.arccos(e.x2_direction[0])) <= 0.01 + 1e-9
        assert np.degrees(np.arccos(e.z_direction[2])) <= 0.4 + 1e-9
        assert 0.0 <= e.s_y_mm <= 400.0 and 0.0 <= e.s_z_mm <= 50.0
        for k in (e.k_x1, e.k_x2, e.k_y, e.k_z):
            assert abs(k - 1.0) <= 400e-6


def test_paper_table3_directions_reproduce_its_angles() -> None:
    with (PAPER / "table3_parameters.csv").open() as fh:
        rows = {r[0]: r[1:4] for r in csv.reader(fh)}
    e = InstallationErrors.paper_table3()
    np.testing.assert_allclose(
        np.degrees(np.arccos(e.z_direction)), [float(v) for v in rows["psi_deg"]], atol=2e-4
    )
    np.testing.assert_allclose(
        np.degrees(np.arccos(e.x2_direction[1:])),
        [float(v) for v in rows["theta_deg"][1:]],
        atol=2e-4,
    )
    np.testing.assert_allclose(e.x2_origin_offset_mm, [float(v) for v in rows["h_mm"]])


def test_bad_gantry_input_is_rejected() -> None:
    g = VirtualGantry()
    with pytest.raises(GantryTruthError, match="shape"):
        g.tool_point_mm(np.zeros((3, 2)))
    with pytest.raises(GantryTruthError, match="finite"):
        g.readings_for_point_mm([np.nan, 0.0, 0.0])
    with pytest.raises(GantryTruthError, match="unit"):
        InstallationErrors(z_direction=np.array([0.0, 0.0, 2.0]))
    with pytest.raises(GantryTruthError, match="k_y"):
        InstallationErrors(k_y=1.5)


# ------------------------------------------------------------------------------ the part


def test_part_deviations_reproducible_from_seed() -> None:
    a, b, c = VirtualPart(seed=42), VirtualPart(seed=42), VirtualPart(seed=43)
    ta, tb, tc = a.true_points_part_mm(), b.true_points_part_mm(), c.true_points_part_mm()
    assert set(ta) >= set(MEASURED_IDS) | {"P5", "P6"}
    for k in ta:
        np.testing.assert_array_equal(ta[k], tb[k])
    assert any(np.linalg.norm(ta[k] - tc[k]) > 1e-3 for k in ta)


def test_part_deviation_spread_follows_sigmas() -> None:
    design = _table("table1_design.csv")
    flange: list[NDArray[np.float64]] = []
    arm: list[NDArray[np.float64]] = []
    for seed in range(300):
        t = VirtualPart(seed=seed, sigma_flange_mm=0.15, sigma_arm_mm=0.3).true_points_part_mm()
        flange.extend(t[k] - design[k] for k in ("P1", "P2", "P3", "P4"))
        arm.extend((t[k] - design[k])[:2] for k in ("P5", "P6"))
    assert np.std(flange) == pytest.approx(0.15, rel=0.06)
    assert np.std(arm) == pytest.approx(0.3, rel=0.06)


def test_explicit_deviations_and_perfect_part() -> None:
    design = _table("table1_design.csv")
    perfect = VirtualPart().true_points_part_mm()
    for k, v in design.items():
        np.testing.assert_allclose(perfect[k], v, atol=1e-12)
    part = VirtualPart(deviations_mm={"P2": [0.1, -0.2, 0.3], "P6": [0.5, 0.0, 0.0]})
    t = part.true_points_part_mm()
    np.testing.assert_allclose(t["P2"] - design["P2"], [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(t["P6"] - design["P6"], [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(t["P1"], design["P1"], atol=1e-12)
    with pytest.raises(WorldError, match="P9"):
        VirtualPart(deviations_mm={"P9": [0, 0, 0]})
    with pytest.raises(WorldError, match="z = 0"):
        VirtualPart(deviations_mm={"P5": [0, 0, 0.1]})


@pytest.mark.parametrize("seed", [0, 1, 2, 17, 123])
def test_true_arm_points_lie_on_the_arc_through_the_poses(seed: int) -> None:
    t = VirtualPart(seed=seed).true_points_part_mm()
    for k in ("P5", "P6"):
        poses = np.array([t[f"{k}.{i}"] for i in (1, 2, 3)])
        cut = _circle_cut_z(poses, ARM_PLANE_Z_MM, near=t[k])
        assert t[k][2] == pytest.approx(ARM_PLANE_Z_MM, abs=1e-12)
        np.testing.assert_allclose(cut, t[k], atol=1e-9)
        # the poses are not the crossing itself (the SCARA misses it by its pose offset)
        assert min(np.linalg.norm(poses - t[k], axis=1)) > 1e-3


def test_arm_geometry_matches_the_papers_raw_data() -> None:
    raw = _table("table4_raw.csv")
    t = VirtualPart().true_points_part_mm()
    for k in ("P5", "P6"):
        paper = np.array([raw[f"{k}.{i}"] for i in (1, 2, 3)])
        ours = np.array([t[f"{k}.{i}"] for i in (1, 2, 3)])
        c_paper, _, r_paper = _circle(paper)
        c_ours, _, r_ours = _circle(ours)
        assert r_ours == pytest.approx(r_paper, abs=1.0)
        assert abs(ARM_RADIUS_MM - r_paper) < 1.0

        def spread(p: NDArray[np.float64], c: NDArray[np.float64]) -> list[float]:
            d = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
            return [float(np.degrees(np.arccos(np.clip(d[0] @ d[i], -1, 1)))) for i in (1, 2)]

        np.testing.assert_allclose(spread(ours, c_ours), spread(paper, c_paper), atol=0.2)


# ------------------------------------------------------------------------------ placement


def _kabsch(src: NDArray[np.float64], dst: NDArray[np.float64]) -> tuple[Rotation, NDArray]:
    sc, dc = src.mean(0), dst.mean(0)
    rot, _ = Rotation.align_vectors(dst - dc, src - sc)
    return rot, dc - rot.apply(sc)


def test_nominal_placement_is_near_the_papers() -> None:
    design, raw = _table("table1_design.csv"), _table("table4_raw.csv")
    ids = ["P1", "P2", "P3", "P4"]
    rot, trans = _kabsch(np.array([design[k] for k in ids]), np.array([raw[k] for k in ids]))
    nominal = Placement.nominal_fixture()
    assert np.degrees((rot.inv() * nominal.rotation).magnitude()) < 0.1
    assert np.linalg.norm(nominal.translation_mm - trans) < 1.0
    # 180 deg about x: the part's z points down in the cell
    np.testing.assert_allclose(nominal.apply_vectors([0, 0, 1.0]), [0, 0, -1.0], atol=1e-12)


def test_load_scatter_is_small_and_seeded() -> None:
    world = World(seed=4)
    nominal = world.true_points_cell_mm(world.part)
    a = world.true_points_cell_mm(world.load(world.part, np.random.default_rng(9)))
    b = world.true_points_cell_mm(world.load(world.part, np.random.default_rng(9)))
    shifts = [np.linalg.norm(a[k] - nominal[k]) for k in nominal]
    assert 1e-4 < max(shifts) < 1.0
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    # a rigid motion: all distances kept
    ids = list(nominal)
    pn = np.array([nominal[k] for k in ids])
    pa = np.array([a[k] for k in ids])
    dn = np.linalg.norm(pn[:, None] - pn[None], axis=-1)
    da = np.linalg.norm(pa[:, None] - pa[None], axis=-1)
    np.testing.assert_allclose(da, dn, atol=1e-9)


# ------------------------------------------------------------------------------ world


def test_raw_measurements_reproduce_truth_to_sensor_noise() -> None:
    world = World(seed=7, sensor_noise_mm=0.01)
    ld = world.load(world.part)
    truth = world.true_points_cell_mm(ld)
    residuals = []
    for i in range(40):
        raw = world.raw_measurements(ld, np.random.default_rng(i))
        assert list(raw) == list(MEASURED_IDS)
        back = world.gantry.tool_point_mm(np.array([raw[k] for k in MEASURED_IDS]))
        residuals.append(back - np.array([truth[k] for k in MEASURED_IDS]))
    res = np.array(residuals)
    assert np.std(res) == pytest.approx(0.01, rel=0.1)
    assert abs(np.mean(res)) < 0.002
    # the raw readings are *not* the truth: the installation errors show
    raw = world.raw_measurements(ld)
    assert max(np.linalg.norm(raw[k] - truth[k]) for k in MEASURED_IDS) > 0.5


def test_perfect_world_readings_are_the_true_points() -> None:
    world = World(seed=1, installation_errors=InstallationErrors.none(), sensor_noise_mm=0.0)
    truth = world.true_points_cell_mm(world.golden)
    raw = world.raw_measurements(world.golden)
    for k in MEASURED_IDS:
        np.testing.assert_allclose(raw[k], truth[k], atol=1e-10)


def test_same_seed_same_world() -> None:
    a, b = World(seed=12), World(seed=12)
    assert a.installation_errors is not None and b.installation_errors is not None
    assert a.installation_errors.as_dict() == b.installation_errors.as_dict()
    ra, rb = a.raw_measurements(a.load(a.part)), b.raw_measurements(b.load(b.part))
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k])


def test_golden_sample_is_the_papers_cmm_data() -> None:
    with (PAPER / "table2_golden.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    ref = GoldenSample().reference_mm()
    for r in rows:
        cmm = np.array([float(r["cmm_x"]), float(r["cmm_y"]), float(r["cmm_z"])])
        n = 3 if r["feature"] in ("P1", "P2", "P3", "P4") else 2  # P5/P6 live on z = -78.2
        np.testing.assert_allclose(ref[r["feature"]][:n], cmm[:n], atol=1e-9)
    noisy = GoldenSample(cmm_noise_mm=0.002, seed=3).reference_mm()
    d = np.array([noisy[k] - ref[k] for k in ref])
    assert 0.0 < np.max(np.abs(d)) < 0.02


def test_calibration_artifact_spans_the_working_volume() -> None:
    art = CalibrationArtifact(seed=0, n_balls=20)
    c = np.array(list(art.reference_mm().values()))
    assert c.shape == (20, 3)
    ext = c.max(0) - c.min(0)
    assert ext[0] > 1000 and ext[1] > 1000 and ext[2] > 150
    world = World(seed=0, sensor_noise_mm=0.0)
    raw = world.raw_measurements(world.artifact)
    assert list(raw) == [f"B{i:02d}" for i in range(1, 21)]


def test_contract_csv(tmp_path: Path) -> None:
    world = World(seed=5)
    raw = world.raw_measurements(world.load(world.part))
    path = world.write_raw_csv(tmp_path / "raw.csv", dict(reversed(list(raw.items()))))
    lines = path.read_text().splitlines()
    assert lines[0] == "feature,x,y,z"
    rows = [ln.split(",") for ln in lines[1:]]
    assert [r[0] for r in rows] == list(MEASURED_IDS)
    for r in rows:
        assert all(len(v.split(".")[1]) == 6 for v in r[1:])
        np.testing.assert_allclose([float(v) for v in r[1:]], raw[r[0]], atol=5.1e-7, rtol=0)
    partial = {k: v for k, v in raw.items() if k != "P5.2"}
    with pytest.raises(WorldError, match=r"P5\.2"):
        world.write_raw_csv(tmp_path / "bad.csv", partial)
