"""ISO 14253-1 classification and the part decision."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cellctl.evaluation.decision import (
    DecisionPolicyError,
    PartDecision,
    classify,
    decide_part,
    feature_status,
)


@pytest.mark.parametrize(
    ("d", "t", "u", "expected"),
    [
        (0.0, 0.5, 0.1, "ok"),
        (0.4, 0.5, 0.1, "ok"),  # |d| = T - U: conformance zone is closed
        (-0.4, 0.5, 0.1, "ok"),
        (0.41, 0.5, 0.1, "uncertain"),
        (0.5, 0.5, 0.1, "uncertain"),
        (0.6, 0.5, 0.1, "uncertain"),  # |d| = T + U: not proven outside
        (0.61, 0.5, 0.1, "out"),
        (-0.61, 0.5, 0.1, "out"),
        (0.5, 0.5, 0.0, "ok"),  # U = 0: the bare tolerance
        (0.5000001, 0.5, 0.0, "out"),
        (0.0, 0.1, 0.2, "uncertain"),  # U > T: conformance can never be proven
        (0.31, 0.1, 0.2, "out"),
        (math.nan, 0.5, 0.1, "uncertain"),
        (0.0, 0.5, math.nan, "uncertain"),
        (0.0, 0.5, math.inf, "uncertain"),
        (math.inf, 0.5, 0.1, "uncertain"),
        (0.0, -0.5, 0.0, "uncertain"),  # invalid tolerance proves nothing
        (0.0, 0.5, -0.1, "uncertain"),  # invalid uncertainty proves nothing
    ],
)
def test_classify_zones(d: float, t: float, u: float, expected: str) -> None:
    assert classify(d, t, u).item() == expected


def test_classify_broadcasts() -> None:
    out = classify([[0.0, 0.45, 0.7]], [0.5, 0.5, 0.5], 0.1)
    assert out.tolist() == [["ok", "uncertain", "out"]]


def test_feature_status_priority() -> None:
    assert feature_status(["ok", "ok", "ok"]) == "ok"
    assert feature_status(["ok", "uncertain", "ok"]) == "uncertain"
    assert feature_status(["uncertain", "out", "ok"]) == "out"
    assert feature_status([]) == "uncertain"
    assert feature_status(["ok", "bogus", "ok"]) == "uncertain"


def _part(
    dev: list[list[float]], unc: float = 0.05, tol: float = 0.5
) -> tuple[
    np.ndarray,
    np.ndarray,
    np.ndarray,
]:
    d = np.array(dev, dtype=float)
    return d, np.full_like(d, tol), np.full_like(d, unc)


def test_decisions_and_policy() -> None:
    ok = _part([[0.1, 0.0, -0.2], [0.0, 0.3, 0.0]])
    assert decide_part(*ok).decision == "accept"
    uncertain = _part([[0.1, 0.0, -0.2], [0.0, 0.47, 0.0]])
    rejected = decide_part(*uncertain, feature_ids=["P1", "P2"])
    assert rejected.decision == "reject"
    assert rejected.feature_status == ("ok", "uncertain")
    assert rejected.reasons == ("P2 uncertain (y), policy reject",)
    assert decide_part(*uncertain, policy="accept").decision == "accept"
    out = _part([[0.1, 0.0, -0.2], [0.0, 0.6, 0.47]])
    res = decide_part(*out, policy="accept", feature_ids=["P1", "P2"])
    assert res.decision == "reject" and res.reasons == ("P2 out of tolerance (y)",)
    with pytest.raises(DecisionPolicyError):
        decide_part(*ok, policy="maybe")


def test_incomplete_or_non_finite_results_never_accept() -> None:
    d, t, u = _part([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert decide_part(d, t, u, expected_features=2).decision == "accept"
    res = decide_part(d, t, u, expected_features=3, policy="accept")
    assert res.decision == "reject" and not res.complete and "incomplete" in res.reasons[0]
    assert decide_part(d[:0], t[:0], u[:0], policy="accept").decision == "reject"
    assert decide_part(d[:, :2], t[:, :2], u[:, :2], policy="accept").decision == "reject"
    assert decide_part(d, t[:1], u, policy="accept").decision == "reject"
    u_nan = u.copy()
    u_nan[1, 2] = np.nan
    res = decide_part(d, t, u_nan, policy="accept", feature_ids=["P1", "P2"])
    assert res.decision == "reject" and "non-finite values for P2" in res.reasons
    blocked = decide_part(d, t, u, policy="accept", blockers=["fit did not converge"])
    assert blocked.decision == "reject" and blocked.reasons == ("fit did not converge",)
    negative = decide_part(d, -t, u, policy="accept", feature_ids=["P1", "P2"])
    assert negative.decision == "reject"
    assert negative.reasons[0] == "negative tolerance or uncertainty for P1, P2"


def test_a_part_decision_cannot_be_built_to_accept_the_unproven() -> None:
    status = np.array([["ok"] * 3])
    with pytest.raises(AssertionError):
        PartDecision(
            "accept", status, ("ok",), "accept", all_finite=False, complete=True, reasons=()
        )
    with pytest.raises(AssertionError):
        PartDecision(
            "accept", status, ("out",), "accept", all_finite=True, complete=True, reasons=()
        )
    with pytest.raises(AssertionError):
        PartDecision(
            "accept", status, ("uncertain",), "reject", all_finite=True, complete=True, reasons=()
        )
    with pytest.raises(AssertionError):
        PartDecision(
            "accept", status, ("ok",), "reject", all_finite=True, complete=False, reasons=()
        )


values = st.one_of(
    st.floats(min_value=-3.0, max_value=3.0),
    st.sampled_from([math.nan, math.inf, -math.inf]),
)


@settings(max_examples=400, deadline=None)
@given(
    n=st.integers(min_value=1, max_value=6),
    data=st.data(),
    policy=st.sampled_from(["reject", "accept"]),
)
def test_property_decision_is_consistent_with_the_characteristics(
    n: int,
    data: st.DataObject,
    policy: str,
) -> None:
    shape = (n, 3)
    d = data.draw(hnp.arrays(np.float64, shape, elements=values))
    t = data.draw(
        hnp.arrays(
            np.float64,
            shape,
            elements=st.one_of(st.floats(min_value=-0.1, max_value=2.0), st.just(math.nan)),
        )
    )
    u = data.draw(
        hnp.arrays(
            np.float64,
            shape,
            elements=st.one_of(st.floats(min_value=-0.1, max_value=1.0), st.just(math.inf)),
        )
    )
    res = decide_part(d, t, u, policy=policy)
    status = classify(d, t, u)
    finite = np.isfinite(d).all() and np.isfinite(t).all() and np.isfinite(u).all()
    any_out = bool((status == "out").any())
    # Independent statement of the rule, characteristic by characteristic.
    proven_ok = (np.abs(d) <= t - u) & (t >= 0) & (u >= 0)
    if any_out or not finite:
        assert res.decision == "reject"
    if res.decision == "accept":
        assert finite and not any_out
        if policy == "reject":
            assert proven_ok.all()
    if finite and proven_ok.all():
        assert res.decision == "accept"
    valid = bool((t >= 0).all() and (u >= 0).all())
    if not valid:
        assert res.decision == "reject"
    if policy == "accept" and finite and valid and not any_out:
        assert res.decision == "accept"
    for i, fs in enumerate(res.feature_status):
        assert fs == feature_status(status[i])
