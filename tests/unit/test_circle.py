"""Circle through three points and its crossing with a plane z = const (paper sec. 5.3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from cellctl.errors import CircleMissesPlaneError, CollinearPointsError, GeometryError
from cellctl.geometry.circle import (
    Circle3D,
    circle_plane_z_intersection,
    circle_through_points,
    lower_arm_point,
    lower_arm_points_batch,
)

PROPERTY = settings(derandomize=True, max_examples=80, deadline=None)

points3 = arrays(np.float64, (3, 3), elements=st.floats(-1000.0, 1000.0))


def _flatness(p: np.ndarray) -> float:
    """2 * area / longest edge^2, computed independently of the module."""
    edges = [p[1] - p[0], p[2] - p[0], p[2] - p[1]]
    longest = max(float(e @ e) for e in edges)
    return float(np.linalg.norm(np.cross(edges[0], edges[1]))) / longest if longest else 0.0


def _crossings_by_angle(circle: Circle3D, z: float) -> np.ndarray:
    """Both crossings with z = const from the angular parametrization (independent of the
    module's chord construction): p(phi) = C + r (e1 cos phi + e2 sin phi)."""
    n = circle.normal
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    a, b = circle.radius_mm * e1[2], circle.radius_mm * e2[2]
    base = math.atan2(b, a)
    spread = math.acos(max(-1.0, min(1.0, (z - circle.center_mm[2]) / math.hypot(a, b))))
    phis = np.array([base + spread, base - spread])
    return circle.center_mm + circle.radius_mm * (
        np.cos(phis)[:, None] * e1 + np.sin(phis)[:, None] * e2
    )


@PROPERTY
@given(points3)
def test_circle_passes_through_its_three_points(p: np.ndarray) -> None:
    assume(_flatness(p) > 1e-3)
    c = circle_through_points(p[0], p[1], p[2])
    dist = np.linalg.norm(p - c.center_mm, axis=1)
    np.testing.assert_allclose(dist, c.radius_mm, rtol=1e-9)
    np.testing.assert_allclose((p - c.center_mm) @ c.normal, 0.0, atol=1e-9 * c.radius_mm)
    assert np.linalg.norm(c.normal) == pytest.approx(1.0)


@PROPERTY
@given(points3, st.floats(-0.999, 0.999), arrays(np.float64, 3, elements=st.floats(-500.0, 500.0)))
def test_crossing_lies_on_circle_and_plane_and_is_nearest(
    p: np.ndarray, frac: float, offset: np.ndarray
) -> None:
    assume(_flatness(p) > 1e-3)
    c = circle_through_points(p[0], p[1], p[2])
    zmin, zmax = c.z_range_mm()
    assume(zmax - zmin > 1e-3 * c.radius_mm)  # not (nearly) horizontal
    z = 0.5 * (zmin + zmax) + frac * 0.5 * (zmax - zmin)
    nominal = c.center_mm + offset
    x = circle_plane_z_intersection(c, z, nominal)
    assert x[2] == z
    assert np.linalg.norm(x - c.center_mm) == pytest.approx(c.radius_mm, rel=1e-7)
    assert abs((x - c.center_mm) @ c.normal) <= 1e-7 * c.radius_mm
    both = _crossings_by_angle(c, z)
    expected = both[np.argmin(np.linalg.norm(both - nominal, axis=1))]
    d_got = np.linalg.norm(x - nominal)
    d_best = np.linalg.norm(expected - nominal)
    assert d_got <= d_best + 1e-6 * c.radius_mm


@PROPERTY
@given(
    arrays(np.float64, 3, elements=st.floats(-1000.0, 1000.0)),
    arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)).filter(lambda v: np.linalg.norm(v) > 0.1),
    st.lists(st.floats(-500.0, 500.0), min_size=3, max_size=3),
)
def test_collinear_points_are_refused(
    base: np.ndarray, direction: np.ndarray, ts: list[float]
) -> None:
    pts = [base + t * direction for t in ts]
    with pytest.raises(CollinearPointsError, match="collinear"):
        circle_through_points(*pts)


def test_nearly_collinear_and_coincident_points_are_refused() -> None:
    with pytest.raises(CollinearPointsError, match=r"flatness .* < 1e-09"):
        circle_through_points([0, 0, 0], [100, 0, 0], [200, 1e-9, 0])
    with pytest.raises(CollinearPointsError, match="coincide"):
        circle_through_points([5, 5, 5], [5, 5, 5], [5, 5, 5])
    # Just above the threshold the circle is still built (huge but finite).
    c = circle_through_points([0, 0, 0], [100, 0, 0], [200, 1e-4, 0])
    assert np.isfinite(c.radius_mm)


@PROPERTY
@given(points3, st.floats(1e-3, 1000.0))
def test_plane_outside_z_range_is_refused_with_numbers(p: np.ndarray, gap: float) -> None:
    assume(_flatness(p) > 1e-3)
    c = circle_through_points(p[0], p[1], p[2])
    zmin, zmax = c.z_range_mm()
    assume(zmax - zmin > 1e-3 * c.radius_mm)
    for z in (zmax + gap * c.radius_mm, zmin - gap * c.radius_mm):
        with pytest.raises(CircleMissesPlaneError, match=r"reaches z in \[.*\] mm; the plane z = "):
            circle_plane_z_intersection(c, z, c.center_mm)


def test_miss_message_carries_range_and_plane() -> None:
    # Vertical circle, centre z = 0, radius 5: reaches z in [-5, 5].
    c = circle_through_points([5, 0, 0], [0, 0, 5], [-5, 0, 0])
    with pytest.raises(CircleMissesPlaneError) as info:
        circle_plane_z_intersection(c, -78.2, [0, 0, -78.2])
    text = str(info.value)
    assert "[-5.000000, 5.000000]" in text and "z = -78.2" in text


def test_horizontal_circle_is_refused() -> None:
    c = circle_through_points([1, 0, 7], [0, 1, 7], [-1, 0, 7])
    for z in (7.0, 3.0):
        with pytest.raises(CircleMissesPlaneError, match="horizontal plane"):
            circle_plane_z_intersection(c, z, [0, 0, z])


def test_known_vertical_circle_crossings_and_tangent() -> None:
    # Circle in the x-z plane, centre (0, 0, 0), radius 5; z = 3 crosses at x = +-4.
    c = circle_through_points([5, 0, 0], [0, 0, 5], [-5, 0, 0])
    np.testing.assert_allclose(
        circle_plane_z_intersection(c, 3.0, [10, 0, 3]), [4, 0, 3], atol=1e-12
    )
    np.testing.assert_allclose(
        circle_plane_z_intersection(c, 3.0, [-10, 0, 3]), [-4, 0, 3], atol=1e-12
    )
    np.testing.assert_allclose(circle_plane_z_intersection(c, 5.0, [1, 0, 0]), [0, 0, 5], atol=1e-6)
    np.testing.assert_allclose(
        lower_arm_point([5, 0, 0], [0, 0, 5], [-5, 0, 0], -3.0, [9, 9, 0]), [4, 0, -3], atol=1e-12
    )


def test_bad_arguments() -> None:
    with pytest.raises(GeometryError, match=r"a must be one point of shape \(3,\)"):
        circle_through_points([0, 0], [1, 0, 0], [0, 1, 0])
    with pytest.raises(GeometryError, match="non-finite"):
        circle_through_points([0, 0, np.nan], [1, 0, 0], [0, 1, 0])
    c = circle_through_points([5, 0, 0], [0, 0, 5], [-5, 0, 0])
    with pytest.raises(GeometryError, match="z_mm must be finite"):
        circle_plane_z_intersection(c, math.nan, [0, 0, 0])
    with pytest.raises(GeometryError, match="nominal_mm"):
        circle_plane_z_intersection(c, 0.0, [0, 0])
    with pytest.raises(GeometryError, match="radius_mm"):
        Circle3D(np.zeros(3), -1.0, np.array([0.0, 0.0, 1.0]))
    with pytest.raises(GeometryError, match="unit vector"):
        Circle3D(np.zeros(3), 1.0, np.array([0.0, 0.0, 2.0]))


def _batch_case(rng: np.random.Generator, n: int) -> tuple[np.ndarray, ...]:
    center = rng.normal(size=(n, 3)) * 100.0
    radius = rng.uniform(20.0, 80.0, size=n)
    # Mostly vertical circles like the SCARA arc, tilted at random.
    normal = np.column_stack([rng.normal(size=n), rng.normal(size=n), 0.3 * rng.normal(size=n)])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    e1 = np.cross(normal, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(normal, e1)
    phis = rng.uniform(0, 2 * np.pi, size=(3, n))
    pts = [
        center + radius[:, None] * (np.cos(ph)[:, None] * e1 + np.sin(ph)[:, None] * e2)
        for ph in phis
    ]
    z = 10.0
    nominal = center + rng.normal(size=(n, 3)) * 50.0
    return pts[0], pts[1], pts[2], np.full(n, z), nominal


def test_batch_matches_scalar_and_marks_failures_with_nan() -> None:
    rng = np.random.default_rng(7)
    a, b, c, zs, nominal = _batch_case(rng, 300)
    a[0] = b[0] = c[0]  # coincident -> collinear
    c[1] = 2 * b[1] - a[1]  # collinear
    a[2, 2] = np.nan  # bad sample
    z = float(zs[0])
    out = lower_arm_points_batch(a, b, c, z, nominal)
    assert out.shape == (300, 3)
    failures = 0
    for i in range(300):
        try:
            expected = lower_arm_point(a[i], b[i], c[i], z, nominal[i])
        except GeometryError:
            assert np.isnan(out[i]).all(), i
            failures += 1
        else:
            np.testing.assert_allclose(out[i], expected, rtol=0, atol=1e-9)
    assert failures >= 3  # the three planted ones, plus circles that miss z = 10
    assert np.isnan(out[:3]).all()


def test_batch_accepts_one_nominal_and_checks_shapes() -> None:
    rng = np.random.default_rng(8)
    a, b, c, _, _ = _batch_case(rng, 20)
    nominal = np.array([0.0, 0.0, 10.0])
    np.testing.assert_array_equal(
        lower_arm_points_batch(a, b, c, 10.0, nominal),
        lower_arm_points_batch(a, b, c, 10.0, np.tile(nominal, (20, 1))),
    )
    with pytest.raises(GeometryError, match="same shape"):
        lower_arm_points_batch(a, b[:5], c, 10.0, nominal)
    with pytest.raises(GeometryError, match=r"p1 must have shape \(B, 3\)"):
        lower_arm_points_batch(a[:, :2], b, c, 10.0, nominal)
    with pytest.raises(GeometryError, match="nominal_mm"):
        lower_arm_points_batch(a, b, c, 10.0, np.zeros((3, 3)))
