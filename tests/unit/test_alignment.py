"""Best fits: the paper's Table 5/6 reproduced, properties of Kabsch, simplex, minimax and RPS."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

import cellctl
from cellctl.alignment import (
    FIT_METHODS,
    FitResult,
    fit_kabsch,
    fit_minimax,
    fit_points,
    fit_rps,
    fit_simplex,
    initial_frame_transform,
    kabsch_batch,
    regular_simplex,
)
from cellctl.alignment.pose import LocalPose
from cellctl.errors import FitError
from cellctl.geometry.circle import lower_arm_point
from cellctl.geometry.transforms import RigidTransform

PAPER = Path(cellctl.__file__).parent / "data" / "paper"
FLANGE = ("P1", "P2", "P3", "P4")
LOWER_Z_MM = -78.2
PROPERTY = settings(derandomize=True, max_examples=40, deadline=None)


def _table(name: str, prefix: str = "") -> dict[str, np.ndarray]:
    with (PAPER / name).open(newline="") as fh:
        return {
            row["feature"]: np.array([float(row[prefix + a]) for a in "xyz"])
            for row in csv.DictReader(fh)
        }


DESIGN = _table("table1_design.csv")
RAW = _table("table4_raw.csv")
T5_WITHOUT = _table("table5_transformed.csv", "without_")
T6_WITHOUT = _table("table6_deviations.csv", "without_")
D4 = np.array([DESIGN[p] for p in FLANGE])
M4 = np.array([RAW[p] for p in FLANGE])


def _lower_arm(t: RigidTransform) -> dict[str, np.ndarray]:
    out = {}
    for f in ("P5", "P6"):
        p1, p2, p3 = (t.apply(RAW[f"{f}.{k}"]) for k in (1, 2, 3))
        out[f] = lower_arm_point(p1, p2, p3, LOWER_Z_MM, DESIGN[f])
    return out


def _random_rigid(rng: np.random.Generator) -> RigidTransform:
    rot = Rotation.random(random_state=rng).as_matrix()
    return RigidTransform(rot, rng.uniform(-2000.0, 2000.0, 3))


# ---------------------------------------------------------------- the paper's numbers


@pytest.mark.parametrize("fit", [fit_kabsch, fit_simplex], ids=["kabsch", "simplex"])
def test_paper_table5_and_table6_without_compensation(fit: object) -> None:
    res = fit(M4, D4)  # type: ignore[operator]
    transformed = res.transform.apply(M4)
    for i, p in enumerate(FLANGE):
        np.testing.assert_allclose(transformed[i], T5_WITHOUT[p], rtol=0, atol=0.005, err_msg=p)
        np.testing.assert_allclose(np.abs(res.deviations_mm[i]), T6_WITHOUT[p], atol=0.005)
    for f, point in _lower_arm(res.transform).items():
        np.testing.assert_allclose(point, T5_WITHOUT[f], rtol=0, atol=0.02, err_msg=f)
        np.testing.assert_allclose(np.abs(point - DESIGN[f]), T6_WITHOUT[f], atol=0.02)


def test_paper_simplex_agrees_with_kabsch() -> None:
    k = fit_kabsch(M4, D4)
    s = fit_simplex(M4, D4)
    assert s.converged and s.method == "simplex"
    gap = np.abs(s.transform.apply(M4) - k.transform.apply(M4)).max()
    assert gap < 1e-6, gap
    lk, ls = _lower_arm(k.transform), _lower_arm(s.transform)
    for f in lk:
        assert np.abs(lk[f] - ls[f]).max() < 1e-5


def test_paper_initial_frame_is_a_good_start() -> None:
    t0 = initial_frame_transform(M4, D4)
    k = fit_kabsch(M4, D4)
    # Within the part's deviations of the optimum: a 1 mm simplex is the right scale.
    assert np.abs(t0.apply(M4) - k.transform.apply(M4)).max() < 0.5
    # The paper's origin rule: the design frame origin (x = 0 for Table 1) lies 438:622
    # along P12 -> P34, so the design frame's origin maps the x coordinate 0.
    p12, p34 = D4[:2].mean(axis=0), D4[2:].mean(axis=0)
    origin = p12 + 438.0 / 1060.0 * (p34 - p12)
    assert origin[0] == pytest.approx(0.0, abs=1e-12)


def test_paper_minimax_lowers_the_largest_deviation() -> None:
    k = fit_kabsch(M4, D4)
    m = fit_minimax(M4, D4)
    assert m.converged
    assert m.max_mm < k.max_mm - 0.01
    # A Chebyshev optimum is held by at least two points at the same largest distance.
    assert np.sum(np.isclose(m.distances_mm, m.max_mm, rtol=0, atol=1e-7)) >= 2


def test_paper_rps_321() -> None:
    locks = {0: "xyz", 1: "xz", 2: "z"}
    r = fit_rps(M4, D4, locks)
    assert r.method == "rps" and r.converged
    dev = r.deviations_mm
    for i, axes in locks.items():
        for a in axes:
            assert abs(dev[i, "xyz".index(a)]) < 1e-9
    # Locked points carry the whole deviation elsewhere: RPS deviations exceed the best fit's.
    assert r.max_mm > fit_kabsch(M4, D4).max_mm


def test_paper_rps_with_p2_locked_along_p1p2_contradicts() -> None:
    # P1 fixed in xyz and P2 in y, z needs |P1 P2| >= the design's yz distance; Table 4's
    # part is shorter, so no rigid pose satisfies these locks.
    needed = np.linalg.norm(D4[0, 1:] - D4[1, 1:])
    assert np.linalg.norm(M4[0] - M4[1]) < needed
    with pytest.raises(FitError, match="contradict"):
        fit_rps(M4, D4, {0: "xyz", 1: "yz", 2: "z"})


# ---------------------------------------------------------------- Kabsch properties

coord = st.floats(-1000.0, 1000.0)
design_sets = st.integers(3, 8).flatmap(lambda n: arrays(np.float64, (n, 3), elements=coord))
rigid = st.builds(
    RigidTransform.from_rotvec,
    arrays(np.float64, 3, elements=st.floats(-1.8, 1.8)),
    arrays(np.float64, 3, elements=st.floats(-3000.0, 3000.0)),
)


def _spread(points: np.ndarray) -> bool:
    sv = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(sv[1] > 1.0 and sv[1] > 1e-3 * sv[0])


@PROPERTY
@given(design_sets, rigid)
def test_kabsch_recovers_an_exact_transform(design: np.ndarray, truth: RigidTransform) -> None:
    assume(_spread(design))
    measured = truth.inverse().apply(design)
    res = fit_kabsch(measured, design)
    np.testing.assert_allclose(res.transform.rotation, truth.rotation, atol=1e-9)
    np.testing.assert_allclose(res.transform.translation_mm, truth.translation_mm, atol=1e-6)
    assert res.max_mm < 1e-7 and res.iterations == 0 and res.converged


@PROPERTY
@given(design_sets, rigid, rigid, st.integers(0, 2**32 - 1))
def test_kabsch_is_invariant_to_a_rigid_motion_of_the_measurement(
    design: np.ndarray, place: RigidTransform, motion: RigidTransform, seed: int
) -> None:
    assume(_spread(design))
    noise = np.random.default_rng(seed).normal(scale=0.5, size=design.shape)
    measured = place.apply(design + noise)
    a = fit_kabsch(measured, design)
    b = fit_kabsch(motion.apply(measured), design)
    np.testing.assert_allclose(b.deviations_mm, a.deviations_mm, atol=1e-8)
    np.testing.assert_allclose(
        b.transform.compose(motion).as_matrix(), a.transform.as_matrix(), atol=1e-8
    )


@pytest.mark.parametrize("mirror", [False, True])
def test_weighted_kabsch_matches_scipy_align_vectors(mirror: bool) -> None:
    rng = np.random.default_rng(11)
    for _ in range(20):
        n = int(rng.integers(3, 9))
        design = rng.normal(size=(n, 3)) * 300.0
        measured = _random_rigid(rng).apply(design + rng.normal(size=(n, 3)) * 20.0)
        if mirror:  # the best orthogonal map is a reflection: the guard must give a rotation
            measured[:, 0] *= -1.0
        w = rng.uniform(0.1, 2.0, n)
        res = fit_kabsch(measured, design, weights=w)
        wn = w / w.sum()
        mc, dc = wn @ measured, wn @ design
        rot, _ = Rotation.align_vectors(design - dc, measured - mc, weights=w)
        np.testing.assert_allclose(res.transform.rotation, rot.as_matrix(), atol=1e-8)
        np.testing.assert_allclose(
            res.transform.translation_mm, dc - rot.as_matrix() @ mc, atol=1e-6
        )
        assert np.linalg.det(res.transform.rotation) == pytest.approx(1.0)


def test_zero_weights_drop_points() -> None:
    rng = np.random.default_rng(12)
    design = rng.normal(size=(6, 3)) * 200.0
    measured = _random_rigid(rng).apply(design + rng.normal(size=(6, 3)))
    w = np.array([1.0, 2.0, 0.0, 1.0, 0.0, 3.0])
    used = w > 0
    a = fit_kabsch(measured, design, weights=w)
    b = fit_kabsch(measured[used], design[used], weights=w[used])
    np.testing.assert_allclose(a.transform.as_matrix(), b.transform.as_matrix(), atol=1e-9)
    assert a.deviations_mm.shape == (6, 3)


def test_kabsch_batch_matches_single_fits() -> None:
    rng = np.random.default_rng(13)
    samples = np.stack(
        [_random_rigid(rng).apply(D4 + rng.normal(size=(4, 3)) * 0.3) for _ in range(64)]
    )
    samples[5, :, 2] *= -1.0  # a mirrored sample exercises the reflection guard in the batch
    rot, trans = kabsch_batch(samples, D4)
    assert rot.shape == (64, 3, 3) and trans.shape == (64, 3)
    for b in (0, 5, 17, 63):
        single = fit_kabsch(samples[b], D4).transform
        np.testing.assert_allclose(rot[b], single.rotation, atol=1e-12)
        np.testing.assert_allclose(trans[b], single.translation_mm, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)


def test_kabsch_batch_bad_inputs() -> None:
    good = np.tile(M4, (3, 1, 1))
    with pytest.raises(FitError, match=r"shape \(B, 4, 3\)"):
        kabsch_batch(good[:, :3], D4)
    with pytest.raises(FitError, match=r"design_mm must have shape \(N, 3\)"):
        kabsch_batch(good, D4[:2])
    bad = good.copy()
    bad[2, 1, 0] = np.nan
    with pytest.raises(FitError, match="sample 2"):
        kabsch_batch(bad, D4)
    with pytest.raises(FitError, match="collinear"):
        kabsch_batch(good, np.outer(np.arange(4.0), [1.0, 2.0, 3.0]))


# ---------------------------------------------------------------- the simplex


@pytest.mark.parametrize("n", [1, 2, 3, 6, 10])
@pytest.mark.parametrize("size", [1e-3, 1.0, 37.5])
def test_regular_simplex_has_all_edges_equal_to_size(n: int, size: float) -> None:
    x0 = np.linspace(-3.0, 5.0, n)
    v = regular_simplex(x0, size)
    assert v.shape == (n + 1, n)
    np.testing.assert_array_equal(v[0], x0)
    edges = np.linalg.norm(v[:, None] - v[None], axis=-1)[np.triu_indices(n + 1, 1)]
    np.testing.assert_allclose(edges, size, rtol=1e-12)


def test_regular_simplex_bad_arguments() -> None:
    with pytest.raises(FitError, match="size"):
        regular_simplex(np.zeros(6), 0.0)
    with pytest.raises(FitError, match="x0"):
        regular_simplex(np.zeros((2, 3)), 1.0)


@PROPERTY
@given(st.integers(0, 2**32 - 1))
def test_simplex_equals_kabsch_and_is_invariant(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 7))
    design = rng.normal(size=(n, 3)) * 300.0
    assume(_spread(design))
    # Four points use the paper's initial frame (any rotation); otherwise the centroid start,
    # from which the search must cover a rotation of up to ~20 degrees.
    if n == 4:
        place = _random_rigid(rng)
    else:
        place = RigidTransform.from_rotvec(rng.normal(scale=0.2, size=3), rng.normal(size=3) * 500)
    measured = place.apply(design + rng.normal(size=(n, 3)) * 0.3)
    k = fit_kabsch(measured, design)
    s = fit_simplex(measured, design)
    assert s.converged
    assert np.abs(s.transform.apply(measured) - k.transform.apply(measured)).max() < 1e-5
    if n == 4:
        motion = _random_rigid(rng)
        s2 = fit_simplex(motion.apply(measured), design)
        np.testing.assert_allclose(s2.deviations_mm, s.deviations_mm, atol=1e-5)


@PROPERTY
@given(st.integers(0, 2**32 - 1))
def test_initial_frame_is_exact_for_a_perfect_part(seed: int) -> None:
    rng = np.random.default_rng(seed)
    truth = _random_rigid(rng)
    measured = truth.inverse().apply(D4)
    t0 = initial_frame_transform(measured, D4)
    np.testing.assert_allclose(t0.as_matrix(), truth.as_matrix(), atol=1e-9)


def test_initial_frame_degenerate_inputs() -> None:
    with pytest.raises(FitError, match="exactly the four points"):
        initial_frame_transform(np.vstack([M4, M4[:1]]), np.vstack([D4, D4[:1]]))
    same_mid = D4.copy()
    same_mid[2:] = D4[:2]
    with pytest.raises(FitError, match="midpoints"):
        initial_frame_transform(M4, same_mid)
    along_x = np.array([[2.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 1], [-1.0, 0, -1]])
    with pytest.raises(FitError, match="parallel"):
        initial_frame_transform(M4, along_x)
    with pytest.raises(FitError, match="ratio"):
        initial_frame_transform(M4, D4, ratio=(438.0, -622.0))


# ---------------------------------------------------------------- minimax


def _max_distance(t: RigidTransform, measured: np.ndarray, design: np.ndarray) -> float:
    return float(np.linalg.norm(t.apply(measured) - design, axis=1).max())


@pytest.mark.parametrize("seed", range(6))
def test_minimax_beats_kabsch_and_is_a_local_optimum(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(4, 9))
    design = rng.normal(size=(n, 3)) * 300.0
    measured = _random_rigid(rng).apply(design + rng.normal(size=(n, 3)) * 0.3)
    k = fit_kabsch(measured, design)
    m = fit_minimax(measured, design)
    assert m.converged
    assert m.max_mm <= k.max_mm + 1e-12
    assert m.max_mm == pytest.approx(_max_distance(m.transform, measured, design), abs=1e-12)
    pose = LocalPose.around(m.transform, design)
    for scale in (1e-2, 1e-3, 1e-4):
        steps = rng.normal(size=(300, 6)) * scale
        worst_gain = max(
            m.max_mm - _max_distance(pose.transform(x), measured, design) for x in steps
        )
        assert worst_gain < 1e-8, (scale, worst_gain)


def test_minimax_is_invariant_to_a_rigid_motion() -> None:
    rng = np.random.default_rng(21)
    motion = _random_rigid(rng)
    a = fit_minimax(M4, D4)
    b = fit_minimax(motion.apply(M4), D4)
    assert b.max_mm == pytest.approx(a.max_mm, abs=1e-9)
    np.testing.assert_allclose(b.deviations_mm, a.deviations_mm, atol=1e-6)


def test_minimax_of_a_perfect_part_is_zero() -> None:
    truth = _random_rigid(np.random.default_rng(22))
    m = fit_minimax(truth.inverse().apply(D4), D4)
    assert m.max_mm < 1e-9


# ---------------------------------------------------------------- RPS


def test_rps_recovers_the_pose_from_the_locked_points_only() -> None:
    rng = np.random.default_rng(31)
    truth = _random_rigid(rng)
    part = D4.copy()
    part[3] += [0.4, -0.3, 0.2]  # P4 deviates; the locked P1-P3 are perfect
    locks = {0: "xyz", 1: "xz", 2: "z"}
    r = fit_rps(truth.inverse().apply(part), D4, locks)
    np.testing.assert_allclose(r.transform.as_matrix(), truth.as_matrix(), atol=1e-8)
    np.testing.assert_allclose(r.deviations_mm[3], [0.4, -0.3, 0.2], atol=1e-8)
    np.testing.assert_allclose(r.deviations_mm[:3], 0.0, atol=1e-8)
    # Rigid motion of the measurement does not change the result.
    motion = _random_rigid(rng)
    r2 = fit_rps(motion.apply(truth.inverse().apply(part)), D4, locks)
    np.testing.assert_allclose(r2.deviations_mm, r.deviations_mm, atol=1e-8)


def test_rps_accepts_redundant_locks_on_a_perfect_part_only() -> None:
    truth = _random_rigid(np.random.default_rng(32))
    locks = {0: "xyz", 1: "xyz", 2: "xyz"}
    r = fit_rps(truth.inverse().apply(D4), D4, locks)
    assert r.max_mm < 1e-8
    with pytest.raises(FitError, match="more than six locked coordinates"):
        fit_rps(M4, D4, locks)


@pytest.mark.parametrize(
    ("locks", "match"),
    [
        ({0: "xyz", 1: "xyz"}, "fix only 5 of the 6"),
        ({0: "z", 1: "z", 2: "z", 3: "z"}, "fix only 3 of the 6"),
        ({0: "xy", 1: "xy", 2: "xy"}, "fix only 5 of the 6"),
        ({0: "zz"}, "repeated"),
        ({0: "xw"}, "unknown axis 'w'"),
        ({7: "x"}, "out of range"),
        ({0: ""}, "must be a string"),
        ({"0": "x"}, "point index"),
        ({}, "non-empty"),
    ],
)
def test_rps_bad_locks(locks: dict[object, str], match: str) -> None:
    with pytest.raises(FitError, match=match):
        fit_rps(M4, D4, locks)  # type: ignore[arg-type]


# ---------------------------------------------------------------- dispatcher, results, inputs


@pytest.mark.parametrize("method", FIT_METHODS)
def test_fit_points_dispatches(method: str) -> None:
    res = fit_points(method, M4, D4)
    assert isinstance(res, FitResult) and res.method == method
    dev = res.transform.apply(M4) - D4
    np.testing.assert_allclose(res.deviations_mm, dev, atol=1e-12)
    dist = np.linalg.norm(dev, axis=1)
    assert res.rms_mm == pytest.approx(math.sqrt(np.mean(dist**2)))
    assert res.max_mm == pytest.approx(dist.max())


def test_fit_points_unknown_method() -> None:
    with pytest.raises(FitError, match="unknown fit method 'lsq'; choose one of kabsch, simplex"):
        fit_points("lsq", M4, D4)


@pytest.mark.parametrize(
    "fit",
    [fit_kabsch, fit_simplex, fit_minimax, lambda m, d: fit_rps(m, d, {0: "xyz", 1: "xz", 2: "z"})],
    ids=["kabsch", "simplex", "minimax", "rps"],
)
@pytest.mark.parametrize(
    ("measured", "design", "match"),
    [
        (M4[:, :2], D4, r"measured_mm must have shape \(N, 3\)"),
        (M4, D4[:3], "same points"),
        (M4[:2], D4[:2], "at least 3 points, got 2"),
        (np.where(np.eye(4, 3, dtype=bool), np.nan, M4), D4, "non-finite value.*row 0"),
        (M4, np.outer(np.arange(4.0), [1.0, 0.5, 0.0]), "design_mm points are collinear"),
        (np.tile(M4[:1], (4, 1)), D4, "measured_mm points are collinear or coincide"),
    ],
)
def test_bad_inputs_give_clear_fit_errors(
    fit: object, measured: np.ndarray, design: np.ndarray, match: str
) -> None:
    with pytest.raises(FitError, match=match):
        fit(measured, design)  # type: ignore[operator]


def test_bad_weights() -> None:
    with pytest.raises(FitError, match=r"shape \(4,\)"):
        fit_kabsch(M4, D4, weights=[1.0, 1.0])
    with pytest.raises(FitError, match=">= 0"):
        fit_kabsch(M4, D4, weights=[1.0, -1.0, 1.0, 1.0])
    with pytest.raises(FitError, match="at least 3 points need a positive weight"):
        fit_kabsch(M4, D4, weights=[1.0, 0.0, 0.0, 1.0])


@settings(max_examples=50, deadline=None)
@given(
    st.lists(st.floats(-5.0, 5.0), min_size=6, max_size=6),
    st.integers(0, 2**31 - 1),
)
def test_simplex_fast_objective_equals_numpy_residual_form(x: list[float], seed: int) -> None:
    # The float-level objective of fit_simplex must equal sum |R q + tau - d|^2 computed with
    # scipy's Rotation (the rotation parameters are mm of arc at the radius of gyration).
    from scipy.spatial.transform import Rotation

    from cellctl.alignment.simplex import _sum_of_squares_objective

    rng = np.random.default_rng(seed)
    q_c = rng.uniform(-700.0, 700.0, (4, 3))
    d_c = rng.uniform(-700.0, 700.0, (4, 3))
    length = 675.0
    xv = np.asarray(x, dtype=np.float64)
    rot = Rotation.from_rotvec(xv[:3] / length).as_matrix()
    r = q_c @ rot.T + xv[3:] - d_c
    expected = float(np.sum(r * r))
    got = _sum_of_squares_objective(q_c, d_c, length)(xv)
    assert got == pytest.approx(expected, rel=1e-12, abs=1e-9)


def test_refine_fit_batch_equals_kabsch_batch() -> None:
    # Monte Carlo trials around one fit: the Gauss-Newton refinement must land on the same
    # least-squares optimum as the batched SVD, to 1e-9 mm at the points and far beyond them.
    from cellctl.alignment.kabsch import refine_fit_batch

    rng = np.random.default_rng(7)
    rot0 = Rotation.random(random_state=3).as_matrix()
    measured = D4 @ rot0.T + np.array([750.0, 705.0, 390.0]) + rng.normal(0.0, 0.5, (4, 3))
    trials = measured + rng.normal(0.0, 0.05, (500, 4, 3))
    start = fit_kabsch(measured, D4).transform
    r1, t1 = kabsch_batch(trials, D4)
    r2, t2 = refine_fit_batch(trials, D4, start)
    far = np.array([[1500.0, -1500.0, 800.0], [0.0, 0.0, 0.0]])
    p1 = np.einsum("bij,nj->bni", r1, far) + t1[:, None, :]
    p2 = np.einsum("bij,nj->bni", r2, far) + t2[:, None, :]
    assert np.abs(p1 - p2).max() < 1e-9
    # One step only is visibly not converged: the test can tell a broken iteration.
    r3, t3 = refine_fit_batch(trials, D4, start, iterations=1)
    p3 = np.einsum("bij,nj->bni", r3, far) + t3[:, None, :]
    assert np.abs(p1 - p3).max() > 1e-12


def test_refine_fit_batch_bad_inputs() -> None:
    from cellctl.alignment.kabsch import refine_fit_batch

    start = RigidTransform.identity()
    with pytest.raises(FitError, match="same N"):
        refine_fit_batch(np.zeros((5, 3, 3)), D4, start)
    bad = np.broadcast_to(D4, (3, 4, 3)).copy()
    bad[1, 2, 0] = np.nan
    with pytest.raises(FitError, match="NaN"):
        refine_fit_batch(bad, D4, start)
