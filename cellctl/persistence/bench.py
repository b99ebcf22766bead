"""Commit latency of :meth:`ResultStore.finish_cycle` (the time a result needs to become
durable). ``python -m cellctl.persistence.bench --db URL [-n N]``; prints JSON with p50/p99 ms.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.store import ResultStore

BENCH_PROVENANCE: dict[str, Any] = {
    "program": {"name": "bench", "version": "1", "sha256": "0" * 64},
    "calibration": None,
    "software_version": "bench",
}


def bench_finish_cycle(url: str, n: int = 200) -> dict[str, Any]:
    """Run ``n`` create/finish pairs with a realistic result (25 features) on ``url``;
    returns the latency statistics of finish_cycle in ms."""
    engine = make_engine(url)
    upgrade(engine)
    store = ResultStore(engine)
    features = [
        {
            "id": f"F{i}",
            "nominal_mm": [100.0 + i, 200.0, 300.0],
            "measured_mm": [100.01 + i, 200.02, 299.99],
            "deviation_mm": [0.01, 0.02, -0.01],
            "tolerance_mm": [0.5, 0.5, 0.5],
            "uncertainty_mm": [0.02, 0.02, 0.02],
            "status": "ok",
        }
        for i in range(25)
    ]
    raw = {f"F{i}": [100.0 + i, 200.0, 300.0] for i in range(25)}
    times = np.empty(n)
    for k in range(n):
        record = store.create_cycle(
            part_id=f"bench-{k}", idempotency_key=None, provenance=BENCH_PROVENANCE
        )
        t0 = time.perf_counter()
        store.finish_cycle(
            record.cycle_id,
            state="done",
            decision="accept",
            fault_code=0,
            fault_text="",
            result={"decision": "accept", "features": features},
            raw_measurements=raw,
            timings={"motion_s": 1.0},
        )
        times[k] = time.perf_counter() - t0
    engine.dispose()
    ms = times * 1e3
    return {
        "backend": engine.dialect.name,
        "n": n,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--db", required=True, metavar="URL")
    p.add_argument("-n", type=int, default=200)
    args = p.parse_args()
    print(json.dumps(bench_finish_cycle(args.db, args.n)))


if __name__ == "__main__":
    main()
