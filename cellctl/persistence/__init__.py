"""Durable cycle results: SQLAlchemy 2 Core tables, Alembic migrations, the result store.

Modules: ``db`` (engines, migrations), ``tables``, ``store`` (``ResultStore``, ``CycleRecord``),
``errors``, ``cli``. SQLite (WAL, ``synchronous=FULL``) by default, PostgreSQL by URL. See
``docs/persistence.md``. Nothing is imported here, so that the ``cellctl`` command does not load
SQLAlchemy and Alembic for commands that store nothing.
"""
