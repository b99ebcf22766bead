"""RigidTransform and validate_points: round trips, composition, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from cellctl.errors import FitError, GeometryError
from cellctl.geometry.transforms import RigidTransform, validate_point, validate_points

PROPERTY = settings(derandomize=True, max_examples=60, deadline=None)

coord = st.floats(-2000.0, 2000.0, allow_nan=False)
# Rotation vectors up to (just below) pi: beyond pi scipy returns the equivalent shorter vector.
rotvecs = arrays(np.float64, 3, elements=st.floats(-1.8, 1.8)).filter(
    lambda v: np.linalg.norm(v) < math.pi - 1e-6
)
translations = arrays(np.float64, 3, elements=coord)
transforms = st.builds(RigidTransform.from_rotvec, rotvecs, translations)
point_sets = st.integers(1, 8).flatmap(lambda n: arrays(np.float64, (n, 3), elements=coord))


@PROPERTY
@given(transforms, point_sets)
def test_inverse_undoes_apply(t: RigidTransform, pts: np.ndarray) -> None:
    back = t.inverse().apply(t.apply(pts))
    np.testing.assert_allclose(back, pts, rtol=0, atol=1e-9)


@PROPERTY
@given(transforms, transforms, point_sets)
def test_compose_is_apply_after_apply(
    a: RigidTransform, b: RigidTransform, pts: np.ndarray
) -> None:
    np.testing.assert_allclose(a.compose(b).apply(pts), a.apply(b.apply(pts)), rtol=0, atol=1e-9)


@PROPERTY
@given(transforms)
def test_compose_with_inverse_is_identity(t: RigidTransform) -> None:
    ident = t.compose(t.inverse())
    np.testing.assert_allclose(ident.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(ident.translation_mm, np.zeros(3), atol=1e-9)


@PROPERTY
@given(transforms, point_sets)
def test_apply_keeps_distances(t: RigidTransform, pts: np.ndarray) -> None:
    moved = t.apply(pts)
    d0 = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d1 = np.linalg.norm(moved[:, None] - moved[None], axis=-1)
    np.testing.assert_allclose(d1, d0, rtol=0, atol=1e-9)


@PROPERTY
@given(rotvecs, translations)
def test_rotvec_and_matrix_round_trips(rv: np.ndarray, tr: np.ndarray) -> None:
    t = RigidTransform.from_rotvec(rv, tr)
    np.testing.assert_allclose(t.as_rotvec(), rv, rtol=0, atol=1e-9)
    assert t.rotation_angle_deg() == pytest.approx(math.degrees(np.linalg.norm(rv)), abs=1e-7)
    m = t.as_matrix()
    np.testing.assert_array_equal(m[3], [0.0, 0.0, 0.0, 1.0])
    again = RigidTransform.from_matrix(m)
    np.testing.assert_array_equal(again.rotation, t.rotation)
    np.testing.assert_array_equal(again.translation_mm, t.translation_mm)


def test_apply_matches_homogeneous_matrix_and_broadcasts() -> None:
    t = RigidTransform.from_rotvec([0.3, -0.2, 1.1], [10.0, -20.0, 5.0])
    pts = np.random.default_rng(3).normal(size=(2, 5, 3)) * 100.0
    homo = np.concatenate([pts, np.ones((2, 5, 1))], axis=-1) @ t.as_matrix().T
    np.testing.assert_allclose(t.apply(pts), homo[..., :3], atol=1e-12)
    np.testing.assert_allclose(t.apply(pts[0, 0]), homo[0, 0, :3], atol=1e-12)


def test_identity_and_known_quarter_turn() -> None:
    p = np.array([[1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(RigidTransform.identity().apply(p), p)
    quarter = RigidTransform.from_rotvec([0.0, 0.0, math.pi / 2], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(quarter.apply([[1.0, 0.0, 0.0]]), [[1.0, 1.0, 0.0]], atol=1e-15)
    assert quarter.rotation_angle_deg() == pytest.approx(90.0)


def test_arrays_are_readonly_copies() -> None:
    rot = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    tr = np.array([1.0, 2.0, 3.0])
    t = RigidTransform(rot, tr)
    tr[0] = 99.0
    assert t.translation_mm[0] == 1.0
    with pytest.raises(ValueError):
        t.rotation[0, 0] = 2.0


@pytest.mark.parametrize(
    ("rotation", "match"),
    [
        (np.diag([1.0, 1.0, -1.0]), "reflection"),
        (np.eye(3) * 1.001, "not orthonormal"),
        (np.array([[1.0, 0.01, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "not orthonormal"),
        (np.eye(2), r"shape \(3, 3\)"),
        (np.full((3, 3), np.nan), "finite"),
        ("not a matrix", "numeric"),
    ],
)
def test_rejects_non_rotations(rotation: object, match: str) -> None:
    with pytest.raises(GeometryError, match=match):
        RigidTransform(rotation, np.zeros(3))  # type: ignore[arg-type]


def test_rejects_bad_translation_rotvec_and_matrix() -> None:
    with pytest.raises(GeometryError, match=r"translation_mm must have shape \(3,\)"):
        RigidTransform(np.eye(3), np.zeros(4))
    with pytest.raises(GeometryError, match="rotvec_rad"):
        RigidTransform.from_rotvec([0.0, np.inf, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(GeometryError, match=r"shape \(4, 4\)"):
        RigidTransform.from_matrix(np.eye(3))
    bad_row = np.eye(4)
    bad_row[3, 0] = 1.0
    with pytest.raises(GeometryError, match="last row"):
        RigidTransform.from_matrix(bad_row)
    with pytest.raises(GeometryError, match=r"\(\.\.\., 3\)"):
        RigidTransform.identity().apply(np.zeros((4, 2)))


def test_validate_points_accepts_and_copies() -> None:
    src = [[1, 2, 3], [4, 5, 6]]
    out = validate_points(src, "pts", 2)
    assert out.dtype == np.float64 and out.shape == (2, 3)
    np.testing.assert_array_equal(validate_point((1, 2, 3), "p"), [1.0, 2.0, 3.0])


@pytest.mark.parametrize(
    ("value", "min_points", "match"),
    [
        (np.zeros((4, 2)), 1, r"measured_mm must have shape \(N, 3\).*\(4, 2\)"),
        (np.zeros(3), 1, r"shape \(N, 3\)"),
        (np.zeros((2, 3)), 3, "at least 3 points, got 2"),
        ([[0.0, 0.0, 0.0], [1.0, np.nan, 0.0]], 1, "non-finite value.*row 1"),
        ([["a", "b", "c"]], 1, "numeric"),
    ],
)
def test_validate_points_errors_name_the_problem(
    value: object, min_points: int, match: str
) -> None:
    with pytest.raises(GeometryError, match=match):
        validate_points(value, "measured_mm", min_points)  # type: ignore[arg-type]
    with pytest.raises(FitError, match=match):
        validate_points(value, "measured_mm", min_points, error=FitError)  # type: ignore[arg-type]
