"""Fixtures: a fresh, migrated database per test on SQLite (temp file) and on PostgreSQL.

PostgreSQL comes from ``$CELLCTL_TEST_POSTGRES_URL`` (CI starts a server and sets it). Unset:
the PostgreSQL variants skip, saying so. Set but unreachable: they FAIL - a CI run must not
pass silently without the database it was promised.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa
from sqlalchemy.engine import Engine

from cellctl.persistence.db import make_engine, upgrade
from cellctl.persistence.store import ResultStore
from cellctl.persistence.tables import metadata

PG_ENV = "CELLCTL_TEST_POSTGRES_URL"

PROVENANCE: dict[str, Any] = {
    "program": {"name": "front-chassis", "version": "1.0", "sha256": "ab" * 32},
    "calibration": {"name": "paper-table3", "version": "2026-01-01", "checksum": "cd" * 32},
    "software_version": "0.1.0",
}


def postgres_url() -> str:
    """The test server's URL; skip when unset, fail when set but unreachable."""
    url = os.environ.get(PG_ENV, "").strip()
    if not url:
        pytest.skip(f"${PG_ENV} is not set: no PostgreSQL server for this run (CI sets it)")
    engine = make_engine(url)
    try:
        with engine.connect() as conn:
            conn.execute(sa.text("SELECT 1"))
    except Exception as exc:
        pytest.fail(f"${PG_ENV} is set ({url}) but the server is unreachable: {exc}")
    finally:
        engine.dispose()
    return url


def reset_postgres(url: str) -> None:
    engine = make_engine(url)
    with engine.begin() as conn:
        tables = ", ".join([*metadata.tables, "alembic_version"])  # every table of the schema
        conn.execute(sa.text(f"DROP TABLE IF EXISTS {tables} CASCADE"))
    engine.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty database (not migrated)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'cellctl.db'}"
        return
    url = postgres_url()
    reset_postgres(url)
    yield url
    reset_postgres(url)


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    """A migrated engine."""
    eng = make_engine(db_url)
    upgrade(eng)
    yield eng
    eng.dispose()


@pytest.fixture
def store(engine: Engine) -> ResultStore:
    return ResultStore(engine)
