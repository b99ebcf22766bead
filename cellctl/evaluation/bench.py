"""Benchmark of one part's evaluation: Kabsch vs simplex vs minimax, with and without U.

All six variants are timed in the same run, interleaved repeat by repeat so that slow drift of
the machine (frequency scaling, other load) affects them alike; ratios are taken against Kabsch
in the same mode. Times are wall-clock (``time.perf_counter``) per complete
:func:`~cellctl.evaluation.evaluate.evaluate_part` call, in milliseconds.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from cellctl.evaluation.evaluate import evaluate_part
from cellctl.evaluation.program import FIT_METHODS, PartProgram

if TYPE_CHECKING:
    from cellctl.calibration.calfile import Calibration

DEFAULT_REPEAT = 50
WARMUP = 2


def bench_evaluate(
    measurements: Mapping[str, ArrayLike],
    program: PartProgram,
    calibration: Calibration | None,
    *,
    repeat: int = DEFAULT_REPEAT,
    methods: tuple[str, ...] = FIT_METHODS,
) -> dict[str, Any]:
    """Time ``evaluate_part`` per fit method, with and without the Monte Carlo uncertainty.

    Returns a JSON-ready report: per mode (``"with_uncertainty"``, ``"without_uncertainty"``)
    and method the median, p95, min and mean in ms and the median ratio to Kabsch.
    """
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, got {repeat}")
    modes = {"with_uncertainty": True, "without_uncertainty": False}
    times: dict[tuple[str, str], list[float]] = {(m, k): [] for m in modes for k in methods}
    for iteration in range(WARMUP + repeat):
        for mode, monte_carlo in modes.items():
            for method in methods:
                start = time.perf_counter()
                evaluate_part(measurements, program, calibration, method, monte_carlo=monte_carlo)
                elapsed_ms = (time.perf_counter() - start) * 1e3
                if iteration >= WARMUP:
                    times[(mode, method)].append(elapsed_ms)

    report: dict[str, Any] = {
        "benchmark": "evaluate",
        "repeat": repeat,
        "program": program.name,
        "calibration": calibration.name if calibration is not None else None,
        "monte_carlo_samples": program.defaults.monte_carlo_samples,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count()},
        "unit": "ms per part",
    }
    for mode in modes:
        base = float(np.median(times[(mode, methods[0])])) if methods else float("nan")
        entries: dict[str, Any] = {}
        for method in methods:
            values = np.asarray(times[(mode, method)])
            median = float(np.median(values))
            entries[method] = {
                "median_ms": median,
                "p95_ms": float(np.percentile(values, 95)),
                "min_ms": float(values.min()),
                "mean_ms": float(values.mean()),
                f"ratio_to_{methods[0]}": median / base if base > 0 else None,
            }
        report[mode] = entries
    return report


def format_bench_report(report: Mapping[str, Any]) -> str:
    """A readable table of :func:`bench_evaluate`'s report."""
    lines = [
        f"cellctl bench evaluate: {report['repeat']} repeats, program {report['program']}, "
        f"calibration {report['calibration'] or 'none'}, "
        f"{report['monte_carlo_samples']} Monte Carlo samples",
    ]
    titles = {
        "with_uncertainty": "uncertainty included",
        "without_uncertainty": "uncertainty excluded",
    }
    for mode, title in titles.items():
        entries: Mapping[str, Mapping[str, float | None]] = report[mode]
        lines.append("")
        lines.append(f"{title}:")
        lines.append(f"  {'method':<9} {'median ms':>10} {'p95 ms':>9} {'min ms':>9} {'ratio':>7}")
        for method, entry in entries.items():
            ratio = next(v for k, v in entry.items() if k.startswith("ratio_to_"))
            ratio_text = f"{ratio:7.2f}" if ratio is not None else "    n/a"
            lines.append(
                f"  {method:<9} {entry['median_ms']:10.3f} {entry['p95_ms']:9.3f} "
                f"{entry['min_ms']:9.3f} {ratio_text}"
            )
    return "\n".join(lines)
