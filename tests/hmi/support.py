"""Shared pieces of the browser tests and the README screenshot script: ``cellctl sim`` in a
subprocess (pattern of tests/service/test_sim_e2e.py) and where Chromium is."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

START_TIMEOUT_S = 40.0
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"]
TOKENS = {
    "plc": "sim-plc-token",
    "operator": "sim-operator-token",
    "engineer": "sim-engineer-token",
}


def find_chromium() -> str | None:
    """$CELLCTL_CHROMIUM, Debian's /usr/lib/chromium/chromium, or ``chromium`` on PATH."""
    for candidate in (
        os.environ.get("CELLCTL_CHROMIUM"),
        "/usr/lib/chromium/chromium",
        shutil.which("chromium"),
    ):
        if candidate and Path(candidate).is_file() and os.access(candidate, os.X_OK):
            return candidate
    return None


class SimProcess:
    """``python -m cellctl sim`` on a free loopback port with its own SQLite file."""

    def __init__(
        self,
        db: Path,
        *,
        seed: int = 5,
        time_scale: float = 50.0,
        wait: bool = True,
        launcher: tuple[str, ...] = ("cellctl", "sim"),
    ):
        """``launcher``: the module and arguments after ``python -m`` (``cellctl sim``, or
        ``tests.hmi.protected_sim`` for a cell with protected reads)."""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", *launcher, "--port", "0", "--db", str(db),
             "--seed", str(seed), "--time-scale", str(time_scale)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.stderr: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()
        self._line: list[str] = []
        assert self.proc.stdout is not None
        stdout = self.proc.stdout
        self._reader = threading.Thread(
            target=lambda: self._line.append(stdout.readline()), daemon=True
        )
        self._reader.start()
        self._url: str | None = None
        if wait:
            self.wait_started()

    def wait_started(self) -> str:
        """Block until the service printed its URL (AssertionError with its stderr if not)."""
        if self._url is None:
            self._reader.join(START_TIMEOUT_S)
            if not self._line or not self._line[0]:
                self.stop()
                raise AssertionError("cellctl sim did not start:\n" + "".join(self.stderr[-30:]))
            self._url = str(json.loads(self._line[0])["url"])
        return self._url

    @property
    def url(self) -> str:
        return self.wait_started()

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for text in self.proc.stderr:
            self.stderr.append(text)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
