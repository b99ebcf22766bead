"""The cell's states and the one table of allowed transitions."""

from __future__ import annotations

from enum import StrEnum

from cellctl.sequencer.faults import IllegalTransition


class CellState(StrEnum):
    """State of the inspection cell (``/api/v1/status`` ``state``)."""

    IDLE = "idle"
    HOMING = "homing"
    READY = "ready"
    RUNNING = "running"
    FAULT = "fault"
    ESTOP = "estop"


S = CellState
TRANSITIONS: dict[CellState, frozenset[CellState]] = {
    # Every state may fall into fault or estop; fault -> fault / estop -> estop refresh the text.
    S.IDLE: frozenset({S.HOMING, S.FAULT, S.ESTOP}),
    S.HOMING: frozenset({S.READY, S.FAULT, S.ESTOP}),
    S.READY: frozenset({S.RUNNING, S.HOMING, S.FAULT, S.ESTOP}),
    S.RUNNING: frozenset({S.READY, S.FAULT, S.ESTOP}),
    # reset(): straight to ready when homing survived, through homing when it was lost.
    S.FAULT: frozenset({S.READY, S.HOMING, S.FAULT, S.ESTOP}),
    S.ESTOP: frozenset({S.READY, S.HOMING, S.FAULT, S.ESTOP}),
}
"""state -> the states it may change to. Anything else raises :class:`IllegalTransition`."""


def check_transition(current: CellState, new: CellState) -> None:
    """Raise :class:`IllegalTransition` unless ``current -> new`` is in :data:`TRANSITIONS`."""
    if new not in TRANSITIONS[current]:
        allowed = ", ".join(sorted(TRANSITIONS[current]))
        raise IllegalTransition(
            f"illegal transition {current} -> {new} (from {current}: {allowed})"
        )
