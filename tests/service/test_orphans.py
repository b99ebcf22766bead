"""SIGKILL of ``cellctl sim`` leaves no process behind: the evaluation workers (children of
the multiprocessing forkserver, not of the service), the forkserver and the resource tracker
all end by themselves within seconds. A real cell under systemd would have them killed with
the control group; a bare ``kill -9`` (or a crash) must not leak them either."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx


def _group_members(pgid: int) -> set[int]:
    """Pids of live processes in process group ``pgid`` (from /proc; zombies excluded)."""
    members = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        state, pgrp = fields[0], int(fields[2])
        if pgrp == pgid and state != "Z":
            members.add(int(entry))
    return members


def test_kill_9_of_the_service_leaves_no_worker_processes(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellctl", "sim", "--port", "0", "--db",
         str(tmp_path / "cell.sqlite"), "--time-scale", "50"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        start_new_session=True,  # its own process group: everything it starts is found by pgid
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        url = json.loads(proc.stdout.readline())["url"]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if httpx.get(f"{url}/api/v1/status", timeout=5).json()["ready"]:
                break
            time.sleep(0.2)
        else:
            raise AssertionError("cellctl sim did not become ready")
        helpers = _group_members(proc.pid) - {proc.pid}
        # the pool warmed up at homing: forkserver, resource tracker and >= 1 worker
        assert len(helpers) >= 2, helpers
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        deadline = time.monotonic() + 10
        left = _group_members(proc.pid)
        while left and time.monotonic() < deadline:
            time.sleep(0.2)
            left = _group_members(proc.pid)
        assert not left, f"processes left behind by the killed service: {sorted(left)}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        with contextlib.suppress(ProcessLookupError):  # whatever a failed run left
            os.killpg(proc.pid, signal.SIGKILL)
