"""Durable cycle results: SQLAlchemy 2 Core tables, Alembic migrations, :class:`ResultStore`.

SQLite (WAL, ``synchronous=FULL``) by default, PostgreSQL by URL. See ``docs/persistence.md``.
"""

from cellctl.persistence.db import database_url, make_engine, upgrade
from cellctl.persistence.errors import (
    CycleNotFoundError,
    CycleStateError,
    PersistenceError,
)
from cellctl.persistence.store import CycleRecord, ResultStore, cycle_csv, make_provenance

__all__ = [
    "CycleNotFoundError",
    "CycleRecord",
    "CycleStateError",
    "PersistenceError",
    "ResultStore",
    "cycle_csv",
    "database_url",
    "make_engine",
    "make_provenance",
    "upgrade",
]
