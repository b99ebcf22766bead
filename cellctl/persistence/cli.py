"""``cellctl results export --since ISO --format csv|json [--db URL] [--out FILE]``.

Read-only: the database must exist and be at this version's schema revision (the service
migrates it at start). ``--db`` defaults to ``$CELLCTL_DB_URL``.
"""

from __future__ import annotations

import argparse
import os
import sys
from datetime import UTC, datetime
from pathlib import Path

from cellctl.persistence.errors import PersistenceError

#: Environment variable with the database URL (the service's setting ``db_url``).
DB_URL_ENV = "CELLCTL_DB_URL"
_SQLITE_HEADER = b"SQLite format 3\x00"


def parse_since(text: str) -> datetime:
    """ISO 8601 date or date-time; without a zone it is taken as UTC."""
    try:
        value = datetime.fromisoformat(text.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not an ISO 8601 date or time: {text!r} (e.g. 2026-12-01 or 2026-12-01T06:00:00Z)"
        ) from None
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _cmd_results_export(args: argparse.Namespace) -> int:
    from cellctl.persistence.db import check_schema, database_url, make_engine
    from cellctl.persistence.store import ResultStore

    url = args.db or os.environ.get(DB_URL_ENV, "").strip()
    if not url:
        raise PersistenceError(
            f"no database: give --db URL (or a SQLite path) or set ${DB_URL_ENV}"
        )
    url = database_url(url)
    if url.startswith("sqlite:///"):
        path = Path(url.removeprefix("sqlite:///"))
        if not path.is_file():  # do not create an empty database by exporting from it
            raise PersistenceError(f"no SQLite database at {path}")
        # Checked before any connection: opening a 0-byte or foreign file would turn it into
        # a (WAL-mode) SQLite database, and an export must not change anything.
        with path.open("rb") as f:
            header = f.read(len(_SQLITE_HEADER))
        if header != _SQLITE_HEADER:
            what = "an empty file" if not header else "not a SQLite database"
            raise PersistenceError(f"{path} is {what}: nothing exported, the file is untouched")
    engine = make_engine(url)
    try:
        check_schema(engine)
        text = ResultStore(engine).export(args.since, args.format)
    finally:
        engine.dispose()
    if args.out:
        from cellctl.calibration.calfile import write_atomically

        try:  # temp file + rename: a failed export never leaves a truncated --out behind
            write_atomically(Path(args.out), text.encode("utf-8"))
        except OSError as exc:
            raise PersistenceError(f"cannot write --out {args.out}: {exc.strerror or exc}") from exc
    else:
        sys.stdout.write(text)
    return 0


def add_results_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``cellctl results export`` (a builder for ``cellctl.cli.COMMANDS``)."""
    p = sub.add_parser("results", help="stored cycle results", description="Stored cycle results.")
    results_sub = p.add_subparsers(dest="results_command", metavar="ACTION", required=True)
    e = results_sub.add_parser(
        "export",
        help="export cycles started since a time, as CSV or JSON",
        description="Export every cycle (all states) started at or after --since, oldest "
        "first. CSV: one row per cycle and feature (cycle_id, part_id, finished_at, decision, "
        "state, fault_code, feature, nominal/measured/deviation x/y/z in mm, status). JSON: "
        '{"since", "count", "cycles": [...]} with the GET /api/v1/cycles/{id} objects plus '
        "provenance, timings and raw measurements.",
    )
    e.add_argument(
        "--since",
        type=parse_since,
        required=True,
        metavar="ISO",
        help="ISO 8601 date or date-time; no zone means UTC",
    )
    e.add_argument("--format", choices=("csv", "json"), default="csv", help="default csv")
    e.add_argument(
        "--db",
        metavar="URL",
        help=f"database URL or SQLite file path (default ${DB_URL_ENV})",
    )
    e.add_argument("--out", metavar="FILE", help="write to FILE instead of stdout")
    e.set_defaults(handler=_cmd_results_export)
