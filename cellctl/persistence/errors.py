"""Errors of the persistence layer (all :class:`~cellctl.errors.CellctlError`)."""

from __future__ import annotations

from cellctl.errors import CellctlError


class PersistenceError(CellctlError):
    """The database could not store or read a result (locked beyond the retries, connection
    lost, schema not at the expected revision, bad data). Never swallowed: a cycle whose
    result cannot be committed must not report a decision."""


class CycleNotFoundError(PersistenceError, KeyError):
    """No cycle with the given id."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class CycleStateError(PersistenceError, ValueError):
    """A cycle transition that the invariants forbid (finishing a finished cycle, a decision
    without state ``done``, ``accept`` with a fault, an unknown state or decision)."""
