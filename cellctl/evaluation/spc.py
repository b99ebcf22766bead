"""Statistical process control of one characteristic: the individuals (X) chart, process
capability and the eight Nelson rules. Pure numpy, no I/O.

The values are one characteristic's per-part measurements in production order (oldest first),
e.g. a feature's deviation along one axis in mm; every result is in the values' unit.

* Individuals chart: centre = mean, sigma = MRbar / d2 with d2 = 1.128 (the moving range of
  two consecutive points), control limits centre +- 3 sigma.
* Capability: Cp = (USL - LSL) / (6 sigma), Cpk = min(USL - mean, mean - LSL) / (3 sigma), with
  the same short-term (moving-range) sigma as the chart; None when n < 2, sigma = 0 or a
  specification limit is missing.
* Trend: the least-squares slope of value against cycle index (unit per cycle).
* Nelson rules (L. S. Nelson, J. Quality Technology 16(4), 1984), with z = (x - centre) / sigma:

  1. one point beyond 3 sigma (|z| > 3);
  2. nine points in a row on the same side of the centre (a point exactly on it breaks the run);
  3. six points in a row steadily increasing, or steadily decreasing (equal neighbours break it);
  4. fourteen points in a row alternating up and down;
  5. two of three points in a row beyond 2 sigma on the same side;
  6. four of five points in a row beyond 1 sigma on the same side;
  7. fifteen points in a row within 1 sigma (|z| < 1), either side;
  8. eight points in a row beyond 1 sigma (|z| > 1), with points on both sides (none within).

  A violation's ``index`` is the point that completes the pattern (the last of its window). A
  longer run flags every point that extends it (e.g. ten on one side: indices 8 and 9). For rules
  5 and 6 the completing point itself must be one of the points beyond the limit (otherwise the
  window ending there repeats a pattern an earlier point already completed). Rules 1 and 5-8
  need sigma > 0; rules 2-4 do not use sigma.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import ArrayLike, NDArray

D2 = 1.128
"""The d2 constant of the moving range of two points (sigma = MRbar / d2)."""

RULE_TEXT: dict[int, str] = {
    1: "one point beyond 3 sigma",
    2: "nine points in a row on the same side of the centre line",
    3: "six points in a row steadily increasing or decreasing",
    4: "fourteen points in a row alternating up and down",
    5: "two of three points beyond 2 sigma on the same side",
    6: "four of five points beyond 1 sigma on the same side",
    7: "fifteen points in a row within 1 sigma",
    8: "eight points in a row beyond 1 sigma on both sides",
}

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


@dataclass(frozen=True)
class Violation:
    """Nelson rule ``rule`` (1..8) completed at point ``index`` (0-based)."""

    rule: int
    index: int
    text: str


@dataclass(frozen=True)
class IndividualsChart:
    """An individuals chart of ``n`` values; None where undefined (see module doc)."""

    n: int
    center: float | None
    ucl: float | None
    lcl: float | None
    mr_bar: float | None
    sigma: float | None
    lsl: float | None
    usl: float | None
    cp: float | None
    cpk: float | None
    trend_per_point: float | None
    violations: tuple[Violation, ...] = field(default=())


def _as_series(values: ArrayLike) -> FloatArray:
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"SPC values must be a 1-D series, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        bad = int(np.flatnonzero(~np.isfinite(x))[0])
        raise ValueError(f"SPC values must be finite; value {bad} is {x[bad]}")
    return x


def moving_range_sigma(values: ArrayLike) -> tuple[float | None, float | None]:
    """(MRbar, sigma = MRbar / 1.128) of the series; (None, None) for fewer than 2 values."""
    x = _as_series(values)
    if x.size < 2:
        return None, None
    mr_bar = float(np.mean(np.abs(np.diff(x))))
    return mr_bar, mr_bar / D2


def capability(
    mean: float, sigma: float | None, lsl: float | None, usl: float | None
) -> tuple[float | None, float | None]:
    """(Cp, Cpk) for a process of ``mean`` and ``sigma`` against [lsl, usl]; None where
    undefined (no sigma, sigma <= 0, or a missing limit). ValueError for lsl > usl."""
    if lsl is not None and usl is not None and lsl > usl:
        raise ValueError(f"lower specification limit {lsl} is above the upper {usl}")
    if sigma is None or not sigma > 0 or lsl is None or usl is None:
        return None, None
    cp = (usl - lsl) / (6.0 * sigma)
    cpk = min(usl - mean, mean - lsl) / (3.0 * sigma)
    return float(cp), float(cpk)


def trend_slope(values: ArrayLike) -> float | None:
    """Least-squares slope of value against point index (unit per point); None for n < 2."""
    x = _as_series(values)
    if x.size < 2:
        return None
    slope, _ = np.polyfit(np.arange(x.size, dtype=np.float64), x, 1)
    return float(slope)


def _window_ends(mask: BoolArray, width: int, need: int) -> BoolArray:
    """Per point: at least ``need`` of the ``width`` points ending there satisfy ``mask``
    (False where no full window ends)."""
    out = np.zeros(mask.size, dtype=bool)
    if mask.size >= width:
        counts = sliding_window_view(mask.astype(np.int64), width).sum(axis=1)
        out[width - 1 :] = counts >= need
    return out


def _runs_all(mask: BoolArray, width: int) -> BoolArray:
    return _window_ends(mask, width, width)


def rule_flags(values: ArrayLike, center: float, sigma: float | None) -> dict[int, BoolArray]:
    """Per Nelson rule 1..8, a boolean array over the points: True where that rule is completed
    (the module doc gives the definitions). Rules needing sigma are all False unless sigma > 0."""
    x = _as_series(values)
    n = x.size
    none = np.zeros(n, dtype=bool)
    flags: dict[int, BoolArray] = {}
    above, below = x > center, x < center
    flags[2] = _runs_all(above, 9) | _runs_all(below, 9)

    d = np.diff(x)
    up = np.concatenate(([False], d > 0))  # point i is above point i-1
    down = np.concatenate(([False], d < 0))
    # six points in a row increasing = five consecutive increases ending at the sixth point
    flags[3] = _runs_all(up, 5) | _runs_all(down, 5)
    # fourteen points alternating = thirteen differences whose consecutive products are < 0
    alternate = np.zeros(n, dtype=bool)
    if n >= 3:
        alternate[2:] = d[1:] * d[:-1] < 0
    flags[4] = _runs_all(alternate, 12)

    if sigma is None or not sigma > 0:
        for rule in (1, 5, 6, 7, 8):
            flags[rule] = none.copy()
        return {k: flags[k] for k in sorted(flags)}
    z = (x - center) / sigma
    flags[1] = np.abs(z) > 3.0
    hi2, lo2 = z > 2.0, z < -2.0
    flags[5] = (_window_ends(hi2, 3, 2) & hi2) | (_window_ends(lo2, 3, 2) & lo2)
    hi1, lo1 = z > 1.0, z < -1.0
    flags[6] = (_window_ends(hi1, 5, 4) & hi1) | (_window_ends(lo1, 5, 4) & lo1)
    flags[7] = _runs_all(np.abs(z) < 1.0, 15)
    flags[8] = _runs_all(hi1 | lo1, 8) & _window_ends(hi1, 8, 1) & _window_ends(lo1, 8, 1)
    return {k: flags[k] for k in sorted(flags)}


def nelson_violations(values: ArrayLike, center: float, sigma: float | None) -> list[Violation]:
    """Every completed Nelson rule as a :class:`Violation`, by index then rule."""
    flags = rule_flags(values, center, sigma)
    found = [(int(i), rule) for rule, mask in flags.items() for i in np.flatnonzero(mask)]
    return [Violation(rule, i, RULE_TEXT[rule]) for i, rule in sorted(found)]


def individuals_chart(
    values: ArrayLike, *, lsl: float | None = None, usl: float | None = None
) -> IndividualsChart:
    """The individuals chart, capability against [``lsl``, ``usl``], trend and Nelson-rule
    violations of ``values`` (oldest first). An empty series gives n = 0 and None everywhere.
    ValueError for a non-1-D or non-finite series, or lsl > usl."""
    x = _as_series(values)
    if lsl is not None and usl is not None and lsl > usl:
        raise ValueError(f"lower specification limit {lsl} is above the upper {usl}")
    if x.size == 0:
        return IndividualsChart(0, None, None, None, None, None, lsl, usl, None, None, None)
    center = float(np.mean(x))
    mr_bar, sigma = moving_range_sigma(x)
    ucl = None if sigma is None else center + 3.0 * sigma
    lcl = None if sigma is None else center - 3.0 * sigma
    cp, cpk = capability(center, sigma, lsl, usl)
    return IndividualsChart(
        n=int(x.size),
        center=center,
        ucl=ucl,
        lcl=lcl,
        mr_bar=mr_bar,
        sigma=sigma,
        lsl=lsl,
        usl=usl,
        cp=cp,
        cpk=cpk,
        trend_per_point=trend_slope(x),
        violations=tuple(nelson_violations(x, center, sigma)),
    )
