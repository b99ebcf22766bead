"""Worker processes that end with the service (evaluation pool, read pool)."""

from __future__ import annotations

import os
import threading
import time

ORPHAN_CHECK_PERIOD_S = 0.5


def exit_with_service(service_pid: int) -> None:
    """Initializer of an evaluation worker: exit when the service process is gone.

    A worker is a child of the forkserver, not of the service, and it holds both ends of its
    call queue, so a SIGKILLed service (or a crash) would leave it, the forkserver and the
    resource tracker running forever (seen in the soak; systemd's control-group kill hides it,
    a bare kill does not). A daemon thread polls the service's pid and ends the worker.
    """

    def watch() -> None:
        while True:
            time.sleep(ORPHAN_CHECK_PERIOD_S)
            try:
                os.kill(service_pid, 0)
            except ProcessLookupError:
                os._exit(0)
            except PermissionError:  # pid reused by another user's process: ours is gone
                os._exit(0)

    threading.Thread(target=watch, name="exit-with-service", daemon=True).start()
