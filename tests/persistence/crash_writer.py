"""Subprocess of test_crash.py: writes cycles as fast as it can, printing ``committed ID``
only after finish_cycle has returned (i.e. after the commit), until it is killed."""

from __future__ import annotations

import sys

from cellctl.persistence.db import make_engine
from cellctl.persistence.store import ResultStore
from tests.persistence.conftest import PROVENANCE


def main(url: str) -> None:
    store = ResultStore(make_engine(url))
    raw = {f"F{i}": [100.0 + i, 200.0, 300.0] for i in range(25)}
    features = [
        {
            "id": f"F{i}",
            "nominal_mm": [100.0 + i, 200.0, 300.0],
            "measured_mm": [100.0 + i, 200.0, 300.0],
            "deviation_mm": [0.0, 0.0, 0.0],
            "status": "ok",
        }
        for i in range(25)
    ]
    n = 0
    while True:
        rec = store.create_cycle(
            part_id=f"crash-{n}", idempotency_key=f"{url}-{n}-{id(store)}", provenance=PROVENANCE
        )
        print("created", rec.cycle_id, flush=True)
        store.finish_cycle(
            rec.cycle_id,
            state="done",
            decision="accept",
            fault_code=0,
            fault_text="",
            result={"decision": "accept", "features": features},
            raw_measurements=raw,
            timings={"n": n},
        )
        print("committed", rec.cycle_id, flush=True)
        n += 1


if __name__ == "__main__":
    main(sys.argv[1])
