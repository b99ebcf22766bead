"""Engines and schema migration.

- :func:`make_engine`: SQLite files get ``journal_mode=WAL``, ``synchronous=FULL`` (a commit
  is on disk when it returns, also across power loss), ``busy_timeout`` and foreign keys;
  write transactions start with ``BEGIN IMMEDIATE`` so that a writer waits for the lock up
  front instead of failing on a read-to-write upgrade. PostgreSQL through psycopg 3.
- :func:`upgrade`: Alembic to head, programmatically (no alembic.ini; the migrations ship as
  package data).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import event
from sqlalchemy.engine import Engine
from sqlalchemy.exc import DBAPIError, OperationalError

from cellctl.persistence.errors import PersistenceError

#: busy_timeout of SQLite connections (ms): how long one statement waits for a lock.
DEFAULT_BUSY_TIMEOUT_MS = 2000
#: Execution option naming the SQLite BEGIN mode ("IMMEDIATE" for writes, "DEFERRED" reads).
BEGIN_OPTION = "cellctl_sqlite_begin"

T = TypeVar("T")


def database_url(path_or_url: str | os.PathLike[str]) -> str:
    """A SQLAlchemy URL: ``path_or_url`` as is when it has a scheme, else a SQLite file URL
    (absolute). ``postgresql://`` is given the psycopg 3 driver."""
    text = os.fspath(path_or_url)
    if "://" not in text:
        return f"sqlite:///{Path(text).resolve()}"
    if text.startswith(("postgresql://", "postgres://")):
        return "postgresql+psycopg://" + text.split("://", 1)[1]
    return text


def _json_dumps(obj: Any) -> str:
    # JSON has no NaN: a non-finite number must fail loudly, not become an unreadable row.
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def make_engine(url: str, *, busy_timeout_ms: int = DEFAULT_BUSY_TIMEOUT_MS) -> Engine:
    """An engine for ``url`` (see :func:`database_url`); SQLite files are tuned for durability
    (WAL + synchronous=FULL). In-memory SQLite is refused: results must survive the process."""
    url = database_url(url)
    try:
        parsed = sa.make_url(url)
    except sa.exc.ArgumentError as exc:
        raise PersistenceError(f"not a database URL: {url!r}") from exc
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        if parsed.database in (None, "", ":memory:"):
            raise PersistenceError("in-memory SQLite cannot keep results; give a file path")
        engine = sa.create_engine(
            parsed,
            json_serializer=_json_dumps,
            connect_args={"timeout": busy_timeout_ms / 1000.0},
        )
        _tune_sqlite(engine, busy_timeout_ms)
        return engine
    if backend == "postgresql":
        return sa.create_engine(
            parsed, json_serializer=_json_dumps, pool_pre_ping=True, pool_recycle=3600
        )
    raise PersistenceError(f"unsupported database {backend!r} in {url!r}: use sqlite or postgresql")


def _tune_sqlite(engine: Engine, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        # The driver must not open transactions itself: we emit BEGIN (see _on_begin).
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        try:
            cur.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
            mode = cur.execute("PRAGMA journal_mode = WAL").fetchone()
            if mode is None or str(mode[0]).lower() != "wal":
                raise PersistenceError(f"SQLite refused WAL journal mode (got {mode!r})")
            cur.execute("PRAGMA synchronous = FULL")
            cur.execute("PRAGMA foreign_keys = ON")
        finally:
            cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: sa.Connection) -> None:
        mode = conn.get_execution_options().get(BEGIN_OPTION, "IMMEDIATE")
        conn.exec_driver_sql(f"BEGIN {mode}")


def is_transient(exc: BaseException) -> bool:
    """A lock, busy or lost-connection error that a retry may overcome."""
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return True
    if isinstance(exc, OperationalError):
        text = str(exc.orig).lower() if exc.orig is not None else str(exc).lower()
        if any(
            s in text
            for s in ("database is locked", "database is busy", "database table is locked")
        ):
            return True
        # PostgreSQL: serialization failure / deadlock / connection trouble.
        sqlstate = getattr(exc.orig, "sqlstate", None)
        if sqlstate is not None and (sqlstate in ("40001", "40P01") or sqlstate[:2] == "08"):
            return True
        if "connection" in text and any(s in text for s in ("closed", "refused", "lost", "reset")):
            return True
    return False


def _migrations_dir() -> str:
    return str(resources.files("cellctl.persistence") / "migrations")


def alembic_config() -> Config:
    """An in-memory Alembic configuration pointing at the packaged migrations."""
    cfg = Config()
    cfg.set_main_option("script_location", _migrations_dir())
    return cfg


def head_revision() -> str:
    """The revision this version of cellctl expects."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:  # pragma: no cover - the package always ships a revision
        raise PersistenceError("no migration revisions are installed")
    return head


def current_revision(engine: Engine) -> str | None:
    """The database's Alembic revision (None for an empty database)."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Run the Alembic migrations up to ``revision`` (default head). Idempotent; run at
    service start. Errors become :class:`PersistenceError`."""
    cfg = alembic_config()
    try:
        with engine.begin() as conn:
            cfg.attributes["connection"] = conn
            command.upgrade(cfg, revision)
    except sa.exc.SQLAlchemyError as exc:
        raise PersistenceError(f"database migration failed: {exc}") from exc


def check_schema(engine: Engine) -> None:
    """Refuse a database that is not at this version's head revision (read-only tools)."""
    try:
        current = current_revision(engine)
    except sa.exc.SQLAlchemyError as exc:
        raise PersistenceError(f"cannot open the database: {exc}") from exc
    head = head_revision()
    if current != head:
        raise PersistenceError(
            f"database schema is at revision {current or 'none (empty database)'}, this "
            f"cellctl expects {head}: start the service once to migrate it"
        )


def with_retries(fn: Callable[[], T], *, what: str, attempts: int, delay_s: float) -> T:
    """``fn()``, retried on transient errors up to ``attempts`` times in all with doubling
    delays; then :class:`PersistenceError` naming ``what``. Other database errors become
    :class:`PersistenceError` at once."""
    import time

    last: BaseException | None = None
    for attempt in range(attempts):
        try:
            return fn()
        except sa.exc.SQLAlchemyError as exc:
            if not is_transient(exc):
                raise PersistenceError(f"{what} failed: {exc.__class__.__name__}: {exc}") from exc
            last = exc
            if attempt + 1 < attempts:
                time.sleep(delay_s * (2**attempt))
    raise PersistenceError(
        f"{what} failed after {attempts} attempts (database locked or unreachable): {last}"
    ) from last


class RetryingStore:
    """Base of the stores (:class:`~cellctl.persistence.store.ResultStore`,
    :class:`~cellctl.persistence.golden_store.GoldenStore`): one transaction per call, retried
    a bounded number of times on a locked database or a lost connection (``attempts``, delays
    doubling from ``retry_delay_s``), then :class:`PersistenceError`."""

    def __init__(self, engine: Engine, *, attempts: int = 5, retry_delay_s: float = 0.05) -> None:
        if attempts < 1:
            raise ValueError(f"attempts must be >= 1, got {attempts}")
        self.engine = engine
        self.attempts = attempts
        self.retry_delay_s = retry_delay_s

    def _write(self, what: str, fn: Callable[[sa.Connection], T]) -> T:
        def attempt() -> T:
            with self.engine.begin() as conn:  # commits (durably) on leaving the block
                return fn(conn)

        return with_retries(attempt, what=what, attempts=self.attempts, delay_s=self.retry_delay_s)

    def _read(self, what: str, fn: Callable[[sa.Connection], T]) -> T:
        def attempt() -> T:
            with self.engine.connect().execution_options(**{BEGIN_OPTION: "DEFERRED"}) as conn:
                return fn(conn)

        return with_retries(attempt, what=what, attempts=self.attempts, delay_s=self.retry_delay_s)
