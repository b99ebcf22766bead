"""The commit-latency benchmark runs (a smoke run; figures are reported, not asserted)."""

from __future__ import annotations

from cellctl.persistence.bench import bench_finish_cycle


def test_bench_finish_cycle_reports_percentiles(db_url: str) -> None:
    stats = bench_finish_cycle(db_url, n=10)
    assert stats["n"] == 10
    assert 0 < stats["p50_ms"] <= stats["p99_ms"] <= stats["max_ms"]
