"""SIGKILL in the middle of a stream of writes: the database opens, is consistent, keeps every
write the killed process had reported committed, and the interrupted cycle is aborted."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import sqlalchemy as sa

from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.store import ResultStore
from cellctl.persistence.tables import cycles

ROOT = Path(__file__).resolve().parents[2]


def _run_and_kill(url: str, committed_before_kill: int, rng: random.Random) -> list[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.persistence.crash_writer", url],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.stdout is not None
    lines: list[str] = []
    committed = 0
    deadline = time.monotonic() + 30
    while committed < committed_before_kill:
        line = proc.stdout.readline()
        assert line, f"writer ended early: {proc.stderr.read() if proc.stderr else ''}"
        lines.append(line)
        committed += line.startswith("committed")
        assert time.monotonic() < deadline, "writer too slow"
    time.sleep(rng.uniform(0.0, 0.01))  # land somewhere inside the next transaction
    proc.send_signal(signal.SIGKILL)
    rest, _ = proc.communicate(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    return lines + rest.splitlines()


def test_sigkill_mid_stream_loses_no_committed_write(db_url: str) -> None:
    engine = make_engine(db_url)
    upgrade(engine)
    engine.dispose()
    rng = random.Random(5)
    all_committed: set[str] = set()
    for round_ in range(2):
        lines = _run_and_kill(db_url, 25 + 10 * round_, rng)
        committed = {ln.split()[1] for ln in lines if ln.startswith("committed")}
        created = {ln.split()[1] for ln in lines if ln.startswith("created")}
        all_committed |= committed
        engine = make_engine(db_url)
        if engine.dialect.name == "sqlite":
            with engine.connect() as conn:
                assert conn.exec_driver_sql("PRAGMA integrity_check").scalar_one() == "ok"
        store = ResultStore(engine)
        with engine.connect() as conn:
            rows = {r.cycle_id: r for r in conn.execute(sa.select(cycles))}
        missing = all_committed - rows.keys()
        assert not missing, f"committed writes lost: {sorted(missing)}"
        for cid in all_committed:
            rec = store.get(cid)
            assert rec is not None and rec.state == "done" and len(rec.features) == 25
            assert rec.raw_measurements is not None and len(rec.raw_measurements) == 25
        # At most the one cycle in flight is still running (its create may have committed
        # before "created" was printed); never one reported finished. Start-up aborts it.
        running = [cid for cid, r in rows.items() if r.state == "running"]
        assert len(running) <= 1 and set(running).isdisjoint(all_committed)
        assert created - committed <= set(running) | {
            c for c, r in rows.items() if r.state == "done"
        }
        assert store.abort_running("killed (test)") == running
        assert all(store.get(cid).state == "aborted" for cid in running)  # type: ignore[union-attr]
        engine.dispose()
