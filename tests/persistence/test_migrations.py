"""The Alembic migrations create exactly tables.metadata, on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext

from cellctl.persistence.db import check_schema, current_revision, head_revision, make_engine
from cellctl.persistence.db import upgrade as run_upgrade
from cellctl.persistence.errors import PersistenceError
from cellctl.persistence.tables import metadata


def test_migration_matches_metadata_exactly(db_url: str) -> None:
    engine = make_engine(db_url)
    assert current_revision(engine) is None
    run_upgrade(engine)
    assert current_revision(engine) == head_revision()
    with engine.connect() as conn:
        ctx = MigrationContext.configure(
            conn, opts={"compare_type": True, "compare_server_default": True}
        )
        assert compare_metadata(ctx, metadata) == []
        tables = set(sa.inspect(conn).get_table_names())
    assert tables == set(metadata.tables) | {"alembic_version"}
    engine.dispose()


def test_upgrade_is_idempotent_and_keeps_data(engine: sa.Engine) -> None:
    with engine.begin() as conn:
        conn.execute(
            sa.text(
                "INSERT INTO audit_log (at, actor_role, actor_name, action, detail) "
                "VALUES (:at, 'engineer', 'e1', 'x', '{}')"
            ),
            {"at": "2026-01-01 00:00:00"},
        )
    run_upgrade(engine)
    with engine.connect() as conn:
        assert conn.execute(sa.text("SELECT count(*) FROM audit_log")).scalar_one() == 1


def test_check_schema_refuses_an_unmigrated_database(db_url: str) -> None:
    engine = make_engine(db_url)
    with pytest.raises(PersistenceError, match="empty database"):
        check_schema(engine)
    run_upgrade(engine)
    check_schema(engine)
    engine.dispose()


def test_sqlite_is_durable_by_default(tmp_path: object) -> None:
    engine = make_engine(f"sqlite:///{tmp_path}/d.db")
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar_one() == "wal"
        assert conn.exec_driver_sql("PRAGMA synchronous").scalar_one() == 2  # FULL
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar_one() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar_one() > 0
    engine.dispose()


def test_bad_urls_are_refused() -> None:
    with pytest.raises(PersistenceError, match="in-memory"):
        make_engine("sqlite://")
    with pytest.raises(PersistenceError, match="unsupported database"):
        make_engine("mysql://u@h/db")
