"""Fault injection for the simulated hardware.

The fault names are a contract (tests, the service's sim API and the HMI use them exactly).
A fault stays active until it is cleared.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable

FAULT_NAMES: tuple[str, ...] = (
    "plc_disconnect",  # the PLC drops its TCP links and refuses new ones
    "plc_silent",  # the PLC keeps the link open but answers nothing
    "axis_alarm",  # an axis alarm is raised (mid-move if a move is under way)
    "estop",  # the e-stop circuit opens
    "door_open",  # the cell door interlock opens
    "heartbeat_stop",  # the PLC's heartbeat counter stops counting
    "scara_fault",  # the SCARA reports a fault
    "laser_garbage",  # random bytes on the laser head's serial line
    "laser_silent",  # the laser head stops answering
    "no_stripe",  # frames without a laser stripe
    "saturated",  # saturated frames
)


class UnknownFaultError(ValueError):
    """A fault name that is not in :data:`FAULT_NAMES`."""


class FaultInjector:
    """A thread-safe set of active faults shared by all simulated devices of one world.

    Devices poll :meth:`active`; listeners registered with :meth:`subscribe` are called (from the
    thread that changed the set) with the new snapshot, for devices that must react at once
    (e.g. dropping TCP links on ``plc_disconnect``).
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._active: set[str] = set()
        self._listeners: list[Callable[[frozenset[str]], None]] = []

    @staticmethod
    def check(name: str) -> str:
        if name not in FAULT_NAMES:
            raise UnknownFaultError(
                f"unknown fault {name!r}; known faults: {', '.join(FAULT_NAMES)}"
            )
        return name

    def inject(self, name: str) -> None:
        self.check(name)
        with self._lock:
            self._active.add(name)
            snap = frozenset(self._active)
        self._notify(snap)

    def clear(self, names: Iterable[str] | None = None) -> None:
        """Clear the given faults, or all of them when ``names`` is None."""
        with self._lock:
            if names is None:
                self._active.clear()
            else:
                for n in names:
                    self._active.discard(self.check(n))
            snap = frozenset(self._active)
        self._notify(snap)

    def active(self, name: str) -> bool:
        with self._lock:
            return name in self._active

    def snapshot(self) -> frozenset[str]:
        with self._lock:
            return frozenset(self._active)

    def subscribe(self, listener: Callable[[frozenset[str]], None]) -> None:
        with self._lock:
            self._listeners.append(listener)

    def unsubscribe(self, listener: Callable[[frozenset[str]], None]) -> None:
        """Remove a listener added by :meth:`subscribe` (no error if it is not registered)."""
        with self._lock:
            self._listeners = [cb for cb in self._listeners if cb is not listener]

    def _notify(self, snap: frozenset[str]) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            listener(snap)
