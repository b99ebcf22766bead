"""Alembic environment for cellctl. Run programmatically (``cellctl.persistence.db.upgrade``):
the caller passes an open connection in ``config.attributes["connection"]``. From the command
line (development), ``sqlalchemy.url`` in an alembic.ini or ``-x url=...`` is used instead."""

from __future__ import annotations

from alembic import context

from cellctl.persistence.tables import metadata

config = context.config


def _configure_and_run(connection: object) -> None:
    context.configure(
        connection=connection,  # type: ignore[arg-type]
        target_metadata=metadata,
        compare_type=True,
        render_as_batch=True,  # SQLite needs batch mode for ALTER in later revisions
    )
    with context.begin_transaction():
        context.run_migrations()


def run() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure_and_run(connection)
        return
    from cellctl.persistence.db import make_engine

    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option(
        "sqlalchemy.url"
    )
    if not url:
        raise RuntimeError("no database: pass -x url=... or set sqlalchemy.url")
    engine = make_engine(url)
    with engine.begin() as conn:
        _configure_and_run(conn)
    engine.dispose()


run()
