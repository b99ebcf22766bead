"""Shared helpers of the bad-input suite: file snapshots, database fingerprints and the
one-line-error check of the command line."""

from __future__ import annotations

import hashlib
import sqlite3
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import pytest

from cellctl.cli import main


@dataclass(frozen=True)
class FileState:
    """What "nothing changed" means for a file: existence, bytes and modification time."""

    exists: bool
    data: bytes = b""
    mtime_ns: int = 0

    @classmethod
    def of(cls, path: Path) -> FileState:
        if not path.exists():
            return cls(False)
        return cls(True, path.read_bytes(), path.stat().st_mtime_ns)


def sqlite_fingerprint(path: Path) -> tuple[bytes, dict[str, int]]:
    """sha256 of the database file and the row count of every table (read-only open)."""
    digest = hashlib.sha256(path.read_bytes()).digest()
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        tables = [r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")]
        counts = {t: con.execute(f'SELECT COUNT(*) FROM "{t}"').fetchone()[0] for t in tables}
    finally:
        con.close()
    return digest, counts


def bundled_text(*parts: str) -> str:
    return (resources.files("cellctl").joinpath("data", *parts)).read_text(encoding="utf-8")


@dataclass(frozen=True)
class CliRun:
    code: int
    out: str
    err: str


def run_cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> CliRun:
    capsys.readouterr()
    code = main(argv)
    captured = capsys.readouterr()
    return CliRun(code, captured.out, captured.err)


def assert_bad_input(run: CliRun, *needles: str, prefix: str = "cellctl: error: ") -> str:
    """Exit 2, nothing on stdout, exactly one line on stderr (no traceback) that starts with
    ``prefix`` and contains every needle; returns that line."""
    lines = [line for line in run.err.splitlines() if not line.startswith("cellctl: warning:")]
    assert run.code == 2, f"exit {run.code}, stderr {run.err!r}"
    assert run.out == "", f"stdout must stay empty on bad input, got {run.out[:200]!r}"
    assert len(lines) == 1, f"expected one error line, got {run.err!r}"
    line = lines[0]
    assert line.startswith(prefix), line
    assert "Traceback" not in run.err
    for needle in needles:
        assert needle in line, f"{needle!r} not in {line!r}"
    return line
