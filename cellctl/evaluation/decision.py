"""Conformance decisions after ISO 14253-1 (decision rules with measurement uncertainty).

A characteristic is one axis of one feature: deviation ``d`` (mm, design frame), symmetric
tolerance ``+-T`` (mm) and expanded uncertainty ``U`` (mm, coverage factor k = 2):

- ``"ok"``: conformance proven, ``|d| <= T - U`` (the measured value lies in the conformance
  zone, the tolerance zone shrunk by U on both sides);
- ``"out"``: non-conformance proven, ``|d| > T + U`` (outside the tolerance zone widened by U);
- ``"uncertain"``: neither can be proven (also whenever d, T or U is not a finite number, or T
  or U is negative: then nothing is proven at all).

A feature is ``"out"`` if any of its axes is out, else ``"uncertain"`` if any is uncertain, else
``"ok"``. The part decision goes to the PLC as accept/reject: reject if any feature is out;
uncertain features are mapped by the policy (default ``"reject"``, ISO 14253-1's rule for the
supplier proving conformance); accept only if every feature is ok (or uncertain under policy
``"accept"``).

The part decision is never ``"accept"`` when a value is non-finite, a feature is missing, the
arrays do not have the expected shape or the caller names a blocker, whatever the policy:
:func:`decide_part` checks those conditions itself rather than trusting the statuses, and
:class:`PartDecision` refuses to exist in a state that violates them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cellctl.errors import CellctlError

Status = Literal["ok", "out", "uncertain"]
Decision = Literal["accept", "reject"]
UncertainPolicy = Literal["reject", "accept"]
STATUSES: tuple[str, ...] = get_args(Status)
UNCERTAIN_POLICIES: tuple[str, ...] = get_args(UncertainPolicy)


class DecisionPolicyError(CellctlError, ValueError):
    """An unknown uncertain-policy name."""


_STATUS_ARRAY = np.array(["ok", "out", "uncertain"])
_OK, _OUT, _UNCERTAIN = 0, 1, 2


def classify(
    deviation_mm: ArrayLike,
    tolerance_mm: ArrayLike,
    uncertainty_mm: ArrayLike,
) -> NDArray[np.str_]:
    """Status of each characteristic (arrays broadcast; any shape). Returns an array of
    ``"ok"`` / ``"out"`` / ``"uncertain"`` strings of the broadcast shape."""
    return _STATUS_ARRAY[_classify_codes(deviation_mm, tolerance_mm, uncertainty_mm)]


def _classify_codes(
    deviation_mm: ArrayLike,
    tolerance_mm: ArrayLike,
    uncertainty_mm: ArrayLike,
) -> NDArray[np.intp]:
    d, t, u = np.broadcast_arrays(
        np.asarray(deviation_mm, dtype=np.float64),
        np.asarray(tolerance_mm, dtype=np.float64),
        np.asarray(uncertainty_mm, dtype=np.float64),
    )
    valid = np.isfinite(d) & np.isfinite(t) & np.isfinite(u) & (t >= 0) & (u >= 0)
    magnitude = np.abs(d)
    with np.errstate(invalid="ignore"):
        ok = valid & (magnitude <= t - u)
        out = valid & (magnitude > t + u)
    codes = np.full(d.shape, _UNCERTAIN, dtype=np.intp)
    codes[ok] = _OK
    codes[out] = _OUT
    return codes


def feature_status(axis_statuses: Sequence[str] | NDArray[np.str_]) -> Status:
    """Combine the statuses of a feature's characteristics: out > uncertain > ok.

    An empty sequence or an unknown status string gives ``"uncertain"`` (nothing proven).
    """
    values = [str(s) for s in np.asarray(axis_statuses).reshape(-1)]
    if "out" in values:
        return "out"
    if not values or any(s != "ok" for s in values):
        return "uncertain"
    return "ok"


@dataclass(frozen=True)
class PartDecision:
    """The part decision with the statuses it was derived from and the reasons for a reject."""

    decision: Decision
    characteristic_status: NDArray[np.str_]  # (F, 3)
    feature_status: tuple[Status, ...]  # (F,)
    policy: UncertainPolicy
    all_finite: bool
    complete: bool
    reasons: tuple[str, ...]
    blockers: tuple[str, ...] = ()  # conditions that forbid accept (e.g. no convergence)

    def __post_init__(self) -> None:
        # The structural guarantee: no instance can say accept with anything unproven.
        if self.decision == "accept" and not (
            self.all_finite
            and self.complete
            and not self.blockers
            and "out" not in self.feature_status
            and (self.policy == "accept" or all(s == "ok" for s in self.feature_status))
        ):
            raise AssertionError(
                "internal error: an accept decision with non-finite values, missing features, "
                "an out-of-tolerance feature or an uncertain one under policy reject"
            )


def decide_part(
    deviation_mm: ArrayLike,
    tolerance_mm: ArrayLike,
    uncertainty_mm: ArrayLike,
    *,
    policy: str = "reject",
    feature_ids: Sequence[str] | None = None,
    expected_features: int | None = None,
    blockers: Sequence[str] = (),
) -> PartDecision:
    """Decide a part from its (F, 3) deviations, tolerances and expanded uncertainties (mm).

    ``expected_features`` (default: ``len(feature_ids)`` if given) is the number of features
    the part program has; fewer rows, a wrong shape or any non-finite value rejects the part.
    ``feature_ids`` only label the reasons. Any entry in ``blockers`` (a reason the result
    cannot be trusted, e.g. a fit that did not converge) rejects the part as well.
    """
    if policy not in UNCERTAIN_POLICIES:
        raise DecisionPolicyError(
            f"uncertain policy must be one of {', '.join(UNCERTAIN_POLICIES)}, got {policy!r}"
        )
    pol: UncertainPolicy = "accept" if policy == "accept" else "reject"
    d = np.asarray(deviation_mm, dtype=np.float64)
    t = np.asarray(tolerance_mm, dtype=np.float64)
    u = np.asarray(uncertainty_mm, dtype=np.float64)
    if expected_features is None and feature_ids is not None:
        expected_features = len(feature_ids)
    reasons: list[str] = list(blockers)

    shapes_ok = d.ndim == 2 and d.shape[1:] == (3,) and t.shape == d.shape and u.shape == d.shape
    complete = (
        shapes_ok
        and d.shape[0] > 0
        and (expected_features is None or d.shape[0] == expected_features)
    )
    if not complete:
        reasons.append(
            f"incomplete result: deviations {d.shape}, tolerances {t.shape}, uncertainties "
            f"{u.shape}, expected ({expected_features if expected_features is not None else 'F'}"
            ", 3)"
        )
    if shapes_ok:
        codes = _classify_codes(d, t, u)
        all_finite = bool(np.isfinite(d).all() and np.isfinite(t).all() and np.isfinite(u).all())
    else:
        codes = np.full((0, 3), _UNCERTAIN, dtype=np.intp)
        all_finite = False
    statuses = _STATUS_ARRAY[codes]
    per_feature = tuple(feature_status(row) for row in statuses)
    ids = (
        list(feature_ids)
        if feature_ids is not None and len(feature_ids) == len(per_feature)
        else [f"#{i + 1}" for i in range(len(per_feature))]
    )

    blocking = list(blockers)
    if shapes_ok:
        with np.errstate(invalid="ignore"):
            negative = (t < 0) | (u < 0)
        if negative.any():
            rows = sorted({int(i) for i in np.argwhere(negative)[:, 0]})
            blocking.append(
                "negative tolerance or uncertainty for "
                + ", ".join(
                    f"#{i + 1}"
                    if feature_ids is None or len(feature_ids) <= i
                    else str(feature_ids[i])
                    for i in rows
                )
            )
            reasons.append(blocking[-1])
    if shapes_ok and not all_finite:
        bad = sorted(
            {ids[i] for i in np.argwhere(~(np.isfinite(d) & np.isfinite(t) & np.isfinite(u)))[:, 0]}
        )
        reasons.append(f"non-finite values for {', '.join(bad)}")
    for fid, status, row in zip(ids, per_feature, statuses, strict=True):
        axes = "".join(axis for axis, s in zip("xyz", row, strict=True) if s == status)
        if status == "out":
            reasons.append(f"{fid} out of tolerance ({axes})")
        elif status == "uncertain" and pol == "reject":
            reasons.append(f"{fid} uncertain ({axes}), policy reject")

    accept = (
        complete
        and all_finite
        and not blocking
        and all(s == "ok" or (s == "uncertain" and pol == "accept") for s in per_feature)
    )
    return PartDecision(
        decision="accept" if accept else "reject",
        characteristic_status=statuses,
        feature_status=per_feature,
        policy=pol,
        all_finite=all_finite,
        complete=complete,
        reasons=tuple(reasons),
        blockers=tuple(blocking),
    )
