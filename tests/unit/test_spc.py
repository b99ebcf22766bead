"""cellctl.evaluation.spc: constructed series that complete exactly one Nelson rule at a known
point, a neutral series that completes none, capability against a hand computation, and
properties (agreement with a plain-loop reading of the rule definitions, invariance of the flags
under shift and scale, Cpk <= Cp)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cellctl.evaluation.spc import (
    D2,
    capability,
    individuals_chart,
    moving_range_sigma,
    nelson_violations,
    rule_flags,
    trend_slope,
)

# Neutral in units of sigma about 0: runs on one side <= 2, monotone runs <= 3 points, no
# alternation beyond 5 points, one point beyond 1 sigma per side every 6, none beyond 2 sigma.
PERIOD = [0.5, -0.5, -0.5, 0.5, 1.5, -1.5]


def neutral(n: int) -> np.ndarray:
    return np.array([PERIOD[i % len(PERIOD)] for i in range(n)], dtype=float)


def reference_flags(x: list[float], c: float, s: float | None) -> dict[int, list[int]]:
    """The rule definitions read literally, one point at a time (no numpy)."""
    n = len(x)
    out: dict[int, list[int]] = {r: [] for r in range(1, 9)}
    for i in range(n):
        if i >= 8 and (
            all(x[j] > c for j in range(i - 8, i + 1)) or all(x[j] < c for j in range(i - 8, i + 1))
        ):
            out[2].append(i)
        if i >= 5 and (
            all(x[j] > x[j - 1] for j in range(i - 4, i + 1))
            or all(x[j] < x[j - 1] for j in range(i - 4, i + 1))
        ):
            out[3].append(i)
        if i >= 13 and all(
            (x[j] - x[j - 1]) * (x[j - 1] - x[j - 2]) < 0 for j in range(i - 11, i + 1)
        ):
            out[4].append(i)
        if s is None or not s > 0:
            continue
        z = [(v - c) / s for v in x]
        if abs(z[i]) > 3:
            out[1].append(i)
        for sign in (1, -1):
            if (
                i >= 2
                and sign * z[i] > 2
                and sum(sign * z[j] > 2 for j in range(i - 2, i + 1)) >= 2
            ):
                out[5].append(i)
            if (
                i >= 4
                and sign * z[i] > 1
                and sum(sign * z[j] > 1 for j in range(i - 4, i + 1)) >= 4
            ):
                out[6].append(i)
        if i >= 14 and all(abs(z[j]) < 1 for j in range(i - 14, i + 1)):
            out[7].append(i)
        w = range(i - 7, i + 1)
        if (
            i >= 7
            and all(abs(z[j]) > 1 for j in w)
            and any(z[j] > 1 for j in w)
            and any(z[j] < -1 for j in w)
        ):
            out[8].append(i)
    return out


def found(x: np.ndarray) -> list[tuple[int, int]]:
    return [(v.rule, v.index) for v in nelson_violations(x, 0.0, 1.0)]


def test_neutral_series_completes_no_rule() -> None:
    x = neutral(60)
    assert found(x) == []
    assert all(v == [] for v in reference_flags(list(x), 0.0, 1.0).values())


def _with(segment: list[float], at: int, n: int = 48) -> np.ndarray:
    x = neutral(n)
    x[at : at + len(segment)] = segment
    return x


# (rule, series, index of the completing point); each built from the rule's definition.
CASES = [
    # one point at 3.5 sigma, replacing the 0.5 at 19
    (1, _with([3.5], 19), 19),
    # nine below the centre (within 1 sigma) after a point above; the point after is above
    (2, _with([-0.3, -0.6] * 4 + [-0.3], 13), 21),
    # six rising points inside 1 sigma, after the 0.5 at 12 and before the -0.5 at 19
    (3, _with([-0.9, -0.6, -0.3, 0.0, 0.3, 0.6], 13), 18),
    # fourteen alternating points 13..26: the first equals the 0.5 before it and the last is
    # repeated (zero differences end the zigzag); +-1.2 keeps runs within 1 sigma short
    (4, _with([0.5, *([-0.2, 1.2, -1.2, 0.2] * 3), -0.2, -0.2], 13), 26),
    # 2 of 3 above 2 sigma: 2.5, 0.5, 2.5 completes at the second 2.5
    (5, _with([2.5, 0.5, 2.5], 18), 20),
    # 4 of 5 below -1 sigma: -1.5, -1.5, 0.5, -1.5, -1.5 (six-point neighbours above)
    (6, _with([-1.5, -1.5, 0.5, -1.5, -1.5], 19), 23),
    # fifteen within 1 sigma (18..32, sides in pairs) between the -1.5 at 17 and a 1.5 at 33
    (7, _with([0.5, -0.5, -0.5, 0.5] * 3 + [0.5, -0.5, -0.5, 1.5], 18), 32),
    # eight beyond 1 sigma on both sides, in pairs, between 0.5s (nothing beyond 2 sigma)
    (8, _with([1.5, 1.5, -1.5, -1.5, 1.5, 1.5, -1.5, -1.5], 19), 26),
]


@pytest.mark.parametrize(("rule", "x", "index"), CASES, ids=[f"rule{c[0]}" for c in CASES])
def test_constructed_series_completes_exactly_its_rule(
    rule: int, x: np.ndarray, index: int
) -> None:
    assert found(x) == [(rule, index)]
    ref = reference_flags(list(x), 0.0, 1.0)
    assert {r: v for r, v in ref.items() if v} == {rule: [index]}


def test_a_longer_run_flags_every_point_that_extends_it() -> None:
    x = _with([-0.3, -0.6] * 5, 11)  # ten below (11..20) between the 1.5 at 10 and a 0.5
    assert found(x) == [(2, 19), (2, 20)]


def test_sigma_free_rules_without_sigma() -> None:
    x = np.arange(8, dtype=float)  # steadily rising and all on one side of -1
    flags = rule_flags(x, -1.0, None)
    assert list(np.flatnonzero(flags[3])) == [5, 6, 7]
    assert not any(flags[r].any() for r in (1, 2, 4, 5, 6, 7, 8))


def test_chart_and_capability_against_a_hand_computation() -> None:
    # moving ranges 0.2, 0.3, 0.2, 0.2 -> MRbar 0.225; mean 50.5 / 5 = 10.1
    x = [10.0, 10.2, 9.9, 10.1, 10.3]
    sigma = 0.225 / 1.128
    c = individuals_chart(x, lsl=9.5, usl=10.9)
    assert c.n == 5
    assert c.center == pytest.approx(10.1, abs=1e-12)
    assert c.mr_bar == pytest.approx(0.225, abs=1e-12)
    assert c.sigma == pytest.approx(sigma, rel=1e-12)
    assert c.ucl == pytest.approx(10.1 + 3 * sigma) and c.lcl == pytest.approx(10.1 - 3 * sigma)
    assert c.cp == pytest.approx(1.4 / (6 * sigma), rel=1e-12)
    assert c.cpk == pytest.approx(0.6 / (3 * sigma), rel=1e-12)  # min(0.8, 0.6)
    # slope Sxy / Sxx: i - 2 = -2..2, x - 10.1 = -0.1, 0.1, -0.2, 0, 0.2 -> 0.5 / 10
    assert c.trend_per_point == pytest.approx(0.05, abs=1e-12)
    assert c.violations == ()


def test_undefined_values_and_bad_input() -> None:
    empty = individuals_chart([])
    assert empty.n == 0 and empty.center is None and empty.cp is None and empty.violations == ()
    one = individuals_chart([0.3], lsl=-1, usl=1)
    assert one.n == 1 and one.center == 0.3 and one.sigma is None and one.cp is None
    assert one.trend_per_point is None
    flat = individuals_chart([0.2] * 10, lsl=-1, usl=1)
    assert flat.sigma == 0.0 and flat.cp is None and flat.cpk is None
    assert individuals_chart([0.1, 0.2]).cp is None  # no specification limits
    assert moving_range_sigma([1.0]) == (None, None)
    assert trend_slope([2.0]) is None
    with pytest.raises(ValueError, match="finite"):
        individuals_chart([0.1, math.nan])
    with pytest.raises(ValueError, match="1-D"):
        individuals_chart([[0.1, 0.2]])
    with pytest.raises(ValueError, match="above the upper"):
        individuals_chart([0.1, 0.2], lsl=1.0, usl=-1.0)


def test_an_outlier_in_a_real_chart_is_rule_1_at_its_index() -> None:
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 0.02, 40)
    x[27] = 0.5  # 25 sigma of the noise
    c = individuals_chart(x)
    assert (1, 27) in [(v.rule, v.index) for v in c.violations]
    mr = np.abs(np.diff(x)).mean()
    assert c.sigma == pytest.approx(mr / D2)


series = st.lists(st.integers(-40, 40), min_size=0, max_size=60)


@settings(max_examples=150, deadline=None)
@given(series)
def test_vectorized_rules_agree_with_the_literal_reading(values: list[int]) -> None:
    x = [float(v) for v in values]
    c = individuals_chart(x)
    center = 0.0 if c.center is None else c.center
    flags = rule_flags(x, center, c.sigma)
    ref = reference_flags(x, center, c.sigma)
    assert {r: list(np.flatnonzero(m)) for r, m in flags.items()} == ref


def _clear_of_thresholds(x: np.ndarray) -> bool:
    c = individuals_chart(x)
    if c.sigma is None or c.sigma == 0 or c.center is None:
        return True
    z = np.abs((x - c.center) / c.sigma)
    return bool(np.min(np.abs(z[:, None] - np.array([0.0, 1.0, 2.0, 3.0]))) > 1e-6)


@settings(max_examples=150, deadline=None)
@given(series, st.sampled_from([-2.0, -1.0, 0.25, 3.0, 1000.0]), st.integers(-500, 500))
def test_rule_flags_are_shift_and_scale_invariant(values: list[int], a: float, b: int) -> None:
    x = np.array(values, dtype=float)
    y = a * x + b
    assume(_clear_of_thresholds(x) and _clear_of_thresholds(y))
    base = [(v.rule, v.index) for v in individuals_chart(x).violations]
    moved = [(v.rule, v.index) for v in individuals_chart(y).violations]
    assert moved == base


@given(
    st.floats(-10, 10),
    st.floats(1e-4, 10),
    st.floats(-10, 10),
    st.floats(1e-3, 20),
)
def test_cpk_never_exceeds_cp(mean: float, sigma: float, lsl: float, width: float) -> None:
    cp, cpk = capability(mean, sigma, lsl, lsl + width)
    assert cp is not None and cpk is not None
    assert cpk <= cp + 1e-12 * max(1.0, abs(cp))
    assert cp == pytest.approx(width / (6 * sigma))
