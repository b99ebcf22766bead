"""``cellctl bench status``: latency of ``GET /api/v1/status`` while cycles run back to back.

Issue 5 asks for ``/api/v1/status`` p99 under 5 ms on loopback while cycles run back to back.
This benchmark starts ``cellctl sim`` as a subprocess (free port, temporary SQLite file), keeps
cycles running with a trigger thread (``POST /api/v1/cycles`` with the plc token whenever
``/status`` says ready) and drives load from a SEPARATE process: a raw-socket HTTP/1.1
keep-alive client (httpx adds ~0.45 ms per request and cannot generate load, see
shared/measured-stack.md). The same load against ``/api/v1/health`` is the baseline: the ratio
status/health is the cost of the status path itself. If ``wrk`` is installed it is run against
``/status`` as a third phase for an independent figure.

Phases run one after the other, each ``duration_s`` long, with cycles running throughout:
status (raw client), health (raw client), status (wrk). Latencies are milliseconds, measured
from the first byte sent to the last byte of the response (``time.perf_counter_ns``).

Register with ``BENCH_COMMANDS.append(add_bench_status_parser)`` in :mod:`cellctl.cli`.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import math
import os
import re
import selectors
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from cellctl.argtypes import int_at_least, positive_float
from cellctl.errors import CellctlError

EXIT_OK = 0
DEFAULT_DURATION_S = 10.0
DEFAULT_CONNECTIONS = 16
DEFAULT_TIME_SCALE = 10.0
#: Upper bound of requests per phase and connection set (memory bound of the latency array).
DEFAULT_MAX_REQUESTS = 2_000_000
PLC_TOKEN = "sim-plc-token"
STATUS_PATH = "/api/v1/status"
HEALTH_PATH = "/api/v1/health"
LOOPBACK = "127.0.0.1"
STARTUP_TIMEOUT_S = 60.0
#: Percentiles reported for every phase (keys p50, p90, p99, plus max).
PERCENTILES = (50, 90, 99)


class BenchStatusError(CellctlError):
    """The status benchmark could not run (sim did not start, no cycle ran, bad option)."""


# --------------------------------------------------------------------------- load generator
# Runs in its own process (``python -m cellctl.service.bench_status --load-worker ...``) so the
# client's own CPU time does not share the bench process's interpreter with the trigger thread.


class _Conn:
    """One keep-alive connection with one request in flight at a time (closed loop)."""

    __slots__ = ("buf", "need", "sent_ns", "sock")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = bytearray()
        self.sent_ns = 0
        self.need = -1  # total bytes of the current response, -1 until its headers are read


_CONTENT_LENGTH = re.compile(rb"\r\ncontent-length:\s*(\d+)", re.IGNORECASE)
_STATUS_LINE = re.compile(rb"^HTTP/1\.[01] (\d{3})")


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection((LOOPBACK, port), timeout=5.0)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setblocking(False)
    return sock


def run_load(
    port: int,
    path: str,
    *,
    connections: int,
    duration_s: float,
    max_requests: int = DEFAULT_MAX_REQUESTS,
) -> dict[str, Any]:
    """Closed-loop GET load on ``127.0.0.1:port``; returns the latency summary (ms).

    ``connections`` keep-alive sockets, each with one request in flight; stops after
    ``duration_s`` seconds or ``max_requests`` completed requests. A response is complete when
    its headers and ``Content-Length`` body bytes have arrived (the service does not use chunked
    encoding on these routes; a response without Content-Length counts as an error). Errors are
    non-200 answers and socket errors (the connection is then reopened).
    """
    request = (
        f"GET {path} HTTP/1.1\r\nHost: {LOOPBACK}:{port}\r\nUser-Agent: cellctl-bench\r\n\r\n"
    ).encode("ascii")
    sel = selectors.DefaultSelector()
    latencies = array("q")
    errors = 0
    non_200 = 0
    socket_errors = 0
    conns: list[_Conn] = []

    def send(conn: _Conn) -> None:
        conn.sent_ns = time.perf_counter_ns()
        conn.sock.sendall(request)  # 60 bytes into an empty socket buffer: never blocks

    def reopen(conn: _Conn) -> _Conn:
        with contextlib.suppress(KeyError, ValueError):
            sel.unregister(conn.sock)
        conn.sock.close()
        fresh = _Conn(_connect(port))
        sel.register(fresh.sock, selectors.EVENT_READ, fresh)
        return fresh

    for _ in range(connections):
        conn = _Conn(_connect(port))
        sel.register(conn.sock, selectors.EVENT_READ, conn)
        conns.append(conn)
    start = time.perf_counter()
    end = start + duration_s
    try:
        for conn in conns:
            send(conn)
        done = 0
        while done < max_requests:
            now = time.perf_counter()
            if now >= end:
                break
            for key, _ in sel.select(timeout=min(0.1, end - now)):
                conn = key.data
                try:
                    chunk = conn.sock.recv(65536)
                    if not chunk:
                        raise ConnectionResetError("server closed the connection")
                except BlockingIOError:
                    continue
                except OSError:
                    socket_errors += 1
                    conn = reopen(conn)
                    send(conn)
                    continue
                conn.buf += chunk
                if conn.need < 0:
                    head_end = conn.buf.find(b"\r\n\r\n")
                    if head_end < 0:
                        continue
                    match = _CONTENT_LENGTH.search(conn.buf, 0, head_end + 2)
                    if match is None:  # cannot frame the response: count it and reconnect
                        errors += 1
                        conn = reopen(conn)
                        send(conn)
                        continue
                    conn.need = head_end + 4 + int(match.group(1))
                if len(conn.buf) < conn.need:
                    continue
                t_ns = time.perf_counter_ns()
                status = _STATUS_LINE.match(conn.buf)
                if status is None or status.group(1) != b"200":
                    non_200 += 1
                latencies.append(t_ns - conn.sent_ns)
                del conn.buf[: conn.need]
                conn.need = -1
                done += 1
                if done < max_requests and time.perf_counter() < end:
                    try:
                        send(conn)
                    except OSError:
                        socket_errors += 1
                        conn = reopen(conn)
                        send(conn)
        elapsed = time.perf_counter() - start
    finally:
        for key in list(sel.get_map().values()):
            key.fileobj.close()  # type: ignore[union-attr]
        sel.close()
    errors += non_200 + socket_errors
    summary = latency_summary(np.frombuffer(latencies, dtype=np.int64) / 1e6)
    return {
        "path": path,
        "connections": connections,
        "duration_s": round(elapsed, 3),
        "requests": len(latencies),
        "requests_per_s": round(len(latencies) / elapsed, 1) if elapsed > 0 else 0.0,
        "errors": errors,
        "non_200": non_200,
        "socket_errors": socket_errors,
        **summary,
    }


def latency_summary(latencies_ms: np.ndarray[Any, np.dtype[np.float64]]) -> dict[str, Any]:
    """p50/p90/p99/max in ms (None for an empty sample)."""
    if latencies_ms.size == 0:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "max_ms": None}
    values = np.percentile(latencies_ms, PERCENTILES)
    out: dict[str, Any] = {
        f"p{p}_ms": round(float(v), 4) for p, v in zip(PERCENTILES, values, strict=True)
    }
    out["max_ms"] = round(float(latencies_ms.max()), 4)
    return out


def _load_in_subprocess(
    port: int, path: str, *, connections: int, duration_s: float, max_requests: int
) -> dict[str, Any]:
    cmd = [
        sys.executable,
        "-m",
        "cellctl.service.bench_status",
        "--load-worker",
        str(port),
        path,
        str(connections),
        repr(duration_s),
        str(max_requests),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=duration_s + 30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode != 0:
        raise BenchStatusError(
            f"load generator for {path} failed (exit {proc.returncode}): {err.strip()[-500:]}"
        )
    result: dict[str, Any] = json.loads(out)
    return result


# --------------------------------------------------------------------------- wrk


_WRK_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 60e3}
_WRK_PERCENTILE = re.compile(r"^\s*(\d+(?:\.\d+)?)%\s+([\d.]+)(us|ms|s|m)\s*$", re.MULTILINE)
_WRK_LATENCY = re.compile(
    r"^\s*Latency\s+([\d.]+)(us|ms|s|m)\s+([\d.]+)(us|ms|s|m)\s+([\d.]+)(us|ms|s|m)", re.MULTILINE
)
_WRK_REQUESTS = re.compile(r"^\s*(\d+) requests in", re.MULTILINE)
_WRK_RATE = re.compile(r"^Requests/sec:\s*([\d.]+)", re.MULTILINE)
_WRK_NON_2XX = re.compile(r"Non-2xx or 3xx responses:\s*(\d+)")
_WRK_SOCKET = re.compile(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)")


def parse_wrk(text: str) -> dict[str, Any]:
    """Parse ``wrk --latency`` output: percentiles (ms), max, requests, rate and errors."""
    out: dict[str, Any] = {}
    for pct, value, unit in _WRK_PERCENTILE.findall(text):
        out[f"p{float(pct):g}_ms"] = round(float(value) * _WRK_UNITS[unit], 4)
    lat = _WRK_LATENCY.search(text)
    if lat is None or not out:
        raise BenchStatusError(f"cannot parse the wrk output: {text.strip()[:300]!r}")
    out["max_ms"] = round(float(lat.group(5)) * _WRK_UNITS[lat.group(6)], 4)
    req = _WRK_REQUESTS.search(text)
    rate = _WRK_RATE.search(text)
    out["requests"] = int(req.group(1)) if req else None
    out["requests_per_s"] = float(rate.group(1)) if rate else None
    non_2xx = _WRK_NON_2XX.search(text)
    sock = _WRK_SOCKET.search(text)
    out["non_2xx"] = int(non_2xx.group(1)) if non_2xx else 0
    out["socket_errors"] = sum(int(g) for g in sock.groups()) if sock else 0
    out["errors"] = out["non_2xx"] + out["socket_errors"]
    return out


def _run_wrk(wrk: str, url: str, connections: int, duration_s: float) -> dict[str, Any]:
    seconds = max(1, math.ceil(duration_s))  # wrk takes whole seconds
    cmd = [wrk, "-t1", "-c", str(connections), "-d", f"{seconds}s", "--latency", url]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 30.0, check=False)
    if proc.returncode != 0:
        raise BenchStatusError(f"wrk failed (exit {proc.returncode}): {proc.stderr.strip()}")
    result = parse_wrk(proc.stdout)
    result["command"] = " ".join(cmd)
    return result


# --------------------------------------------------------------------------- the cell


class _SimProcess:
    """``cellctl sim`` on a free port in its own process group; :meth:`stop` ends the group."""

    def __init__(
        self,
        db: Path,
        log: Path,
        seed: int,
        time_scale: float,
        switch_interval_s: float | None = None,
    ) -> None:
        self._log = log.open("wb")
        # switch_interval_s: sys.setswitchinterval in the service process (an experiment knob:
        # how long a thread may hold the GIL before the event loop gets it back).
        switch = (
            "" if switch_interval_s is None else f"sys.setswitchinterval({switch_interval_s!r}); "
        )
        cmd = [
            sys.executable,
            "-c",
            f"import sys; {switch}from cellctl.cli import main; sys.exit(main(sys.argv[1:]))",
            "sim",
            "--port",
            "0",
            "--db",
            str(db),
            "--seed",
            str(seed),
            "--time-scale",
            repr(time_scale),
        ]
        # Own session: the evaluation worker processes of the service die with it.
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=self._log, start_new_session=True
        )
        self.log_path = log
        self.port = self._read_port()

    def _read_port(self) -> int:
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        line = b""
        try:
            while not line.endswith(b"\n"):
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(timeout=left):
                    raise BenchStatusError(f"cellctl sim did not start in {STARTUP_TIMEOUT_S} s")
                byte = os.read(self.proc.stdout.fileno(), 1)
                if not byte:
                    raise BenchStatusError(
                        f"cellctl sim exited (code {self.proc.wait()}): {self._tail()}"
                    )
                line += byte
        finally:
            sel.close()
        try:
            return int(json.loads(line)["port"])
        except (ValueError, KeyError, TypeError) as exc:
            raise BenchStatusError(f"unexpected first line from cellctl sim: {line!r}") from exc

    def _tail(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace").strip()[-500:]

    def stop(self) -> None:
        try:
            if self.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(timeout=10)
            # SIGKILL whatever is left of the group (the service's worker processes too).
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        finally:
            if self.proc.stdout is not None:
                self.proc.stdout.close()
            self._log.close()


class _Trigger(threading.Thread):
    """Keeps cycles running back to back: POST /cycles whenever /status says ready.

    Polls /status every ``poll_s`` (like a PLC) over its own keep-alive connection and counts
    completed cycles (``last_cycle_id`` reaching a cycle it started) and faulted ones.
    """

    def __init__(self, port: int, poll_s: float = 0.01) -> None:
        super().__init__(name="bench-trigger", daemon=True)
        self.port = port
        self.poll_s = poll_s
        self.stop_event = threading.Event()
        self.lock = threading.Lock()
        self.started_ids: list[str] = []
        self.completed = 0
        self.decisions: dict[str, int] = {}
        self.faults = 0
        self.rejected_triggers = 0
        self.error: str | None = None

    def counts(self) -> tuple[int, int]:
        with self.lock:
            return self.completed, self.faults

    def _request(
        self, conn: http.client.HTTPConnection, method: str, path: str, body: bytes | None = None
    ) -> tuple[int, Any]:
        headers = {"Content-Type": "application/json"} if body is not None else {}
        if method == "POST":
            headers["Authorization"] = f"Bearer {PLC_TOKEN}"
        conn.request(method, path, body=body, headers=headers)
        resp = conn.getresponse()
        return resp.status, json.loads(resp.read() or b"null")

    def run(self) -> None:
        conn = http.client.HTTPConnection(LOOPBACK, self.port, timeout=10)
        pending: str | None = None
        n = 0
        try:
            while not self.stop_event.is_set():
                code, status = self._request(conn, "GET", STATUS_PATH)
                if code != 200:
                    raise BenchStatusError(f"/status answered {code} to the trigger thread")
                if pending is not None and status.get("last_cycle_id") == pending:
                    with self.lock:
                        self.completed += 1
                        decision = str(status.get("last_decision"))
                        self.decisions[decision] = self.decisions.get(decision, 0) + 1
                        if status.get("fault_code"):
                            self.faults += 1
                    pending = None
                if status.get("state") == "fault" and pending is None:
                    # A faulted cycle would stop the back-to-back run: reset like a PLC.
                    self._request(conn, "POST", "/api/v1/reset", b"{}")
                elif status.get("ready") and pending is None:
                    n += 1
                    body = json.dumps({"part_id": f"BENCH-{n}"}).encode()
                    code, answer = self._request(conn, "POST", "/api/v1/cycles", body)
                    if code == 202:
                        pending = str(answer["cycle_id"])
                        with self.lock:
                            self.started_ids.append(pending)
                    else:
                        with self.lock:
                            self.rejected_triggers += 1
                self.stop_event.wait(self.poll_s)
        except (OSError, http.client.HTTPException, ValueError, BenchStatusError) as exc:
            self.error = f"{type(exc).__name__}: {exc}"
        finally:
            conn.close()


@contextlib.contextmanager
def _running_cell(
    seed: int, time_scale: float, switch_interval_s: float | None = None
) -> Iterator[tuple[_SimProcess, _Trigger]]:
    with tempfile.TemporaryDirectory(prefix="cellctl-bench-status-") as tmp:
        sim = _SimProcess(
            Path(tmp) / "bench.sqlite", Path(tmp) / "sim.log", seed, time_scale, switch_interval_s
        )
        trigger: _Trigger | None = None
        try:
            _wait_ready(sim.port)
            trigger = _Trigger(sim.port)
            trigger.start()
            yield sim, trigger
        finally:
            if trigger is not None:
                trigger.stop_event.set()
                trigger.join(timeout=15)
            sim.stop()


def _wait_ready(port: int) -> None:
    """Until /status says ready. A start-up fault (e.g. the PLC's host-heartbeat watchdog
    tripped while the machine was starved of CPU) is reset like a PLC would, once a second."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    last: Any = None
    reset_at = 0.0
    while time.monotonic() < deadline:
        with contextlib.suppress(OSError, http.client.HTTPException, ValueError):
            conn = http.client.HTTPConnection(LOOPBACK, port, timeout=5)
            try:
                conn.request("GET", STATUS_PATH)
                last = json.loads(conn.getresponse().read())
                if (
                    isinstance(last, dict)
                    and last.get("state") == "fault"
                    and time.monotonic() - reset_at > 1.0
                ):
                    reset_at = time.monotonic()
                    auth = {"Authorization": f"Bearer {PLC_TOKEN}"}
                    conn.request("POST", "/api/v1/reset", body=b"", headers=auth)
                    conn.getresponse().read()
            finally:
                conn.close()
            if isinstance(last, dict) and last.get("ready"):
                return
        time.sleep(0.05)
    raise BenchStatusError(f"the simulated cell never became ready: last status {last}")


def _wait_first_cycle(trigger: _Trigger, timeout_s: float) -> None:
    """Start measuring only once a cycle is running, so every phase sees cycles."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with trigger.lock:
            if trigger.started_ids:
                return
        if trigger.error:
            raise BenchStatusError(f"trigger thread failed: {trigger.error}")
        time.sleep(0.01)
    raise BenchStatusError(f"no cycle started within {timeout_s} s")


# --------------------------------------------------------------------------- the benchmark


def bench_status(
    *,
    duration_s: float = DEFAULT_DURATION_S,
    connections: int = DEFAULT_CONNECTIONS,
    time_scale: float = DEFAULT_TIME_SCALE,
    seed: int = 0,
    use_wrk: bool = True,
    max_requests: int = DEFAULT_MAX_REQUESTS,
) -> dict[str, Any]:
    """Run the three phases against a fresh ``cellctl sim``; returns the report (JSON-able).

    Keys: ``status`` and ``health`` (raw-client figures: requests, errors, p50/p90/p99/max ms,
    ``cycles_completed`` during the phase), ``ratio`` (status/health per percentile), ``wrk``
    (wrk against /status, or null when wrk is absent or ``use_wrk`` is false), ``cycles``
    (totals over the run), ``sim_pid`` (the ended ``cellctl sim``, also its process group) and
    the run's settings.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise BenchStatusError(f"duration must be a finite number of seconds > 0, got {duration_s}")
    if connections < 1:
        raise BenchStatusError(f"connections must be >= 1, got {connections}")
    if not (math.isfinite(time_scale) and time_scale > 0):
        raise BenchStatusError(f"time scale must be a finite number > 0, got {time_scale}")
    wrk = shutil.which("wrk") if use_wrk else None
    report: dict[str, Any] = {
        "duration_s": duration_s,
        "connections": connections,
        "time_scale": time_scale,
        "seed": seed,
        "cpu_count": os.cpu_count(),
    }
    with _running_cell(seed, time_scale) as (sim, trigger):
        # The sim leads its own process group (start_new_session): pid == pgid.
        report["sim_pid"] = sim.proc.pid
        _wait_first_cycle(trigger, timeout_s=30.0)
        t0 = time.monotonic()
        phases: list[tuple[str, str]] = [("status", STATUS_PATH), ("health", HEALTH_PATH)]
        for name, path in phases:
            before, _ = trigger.counts()
            result = _load_in_subprocess(
                sim.port,
                path,
                connections=connections,
                duration_s=duration_s,
                max_requests=max_requests,
            )
            after, _ = trigger.counts()
            result["cycles_completed"] = after - before
            report[name] = result
        if wrk is not None:
            before, _ = trigger.counts()
            result = _run_wrk(wrk, f"http://{LOOPBACK}:{sim.port}{STATUS_PATH}", connections,
                              duration_s)  # fmt: skip
            result["cycles_completed"] = trigger.counts()[0] - before
            report["wrk"] = result
        else:
            report["wrk"] = None
        elapsed = time.monotonic() - t0
        completed, faults = trigger.counts()
        if trigger.error:
            raise BenchStatusError(f"trigger thread failed: {trigger.error}")
        with trigger.lock:
            report["cycles"] = {
                "started": len(trigger.started_ids),
                "completed": completed,
                "faulted": faults,
                "decisions": dict(trigger.decisions),
                "rejected_triggers": trigger.rejected_triggers,
                "per_minute": round(60.0 * completed / elapsed, 1) if elapsed > 0 else 0.0,
            }
    report["ratio"] = {
        key: (
            round(report["status"][key] / report["health"][key], 3)
            if report["status"][key] and report["health"][key]
            else None
        )
        for key in ("p50_ms", "p90_ms", "p99_ms", "max_ms")
    }
    return report


def format_bench_status(report: dict[str, Any]) -> str:
    """Readable table of :func:`bench_status`'s report."""
    lines = [
        f"cellctl bench status: {report['connections']} connections, "
        f"{report['duration_s']:g} s per phase, time scale {report['time_scale']:g}, "
        f"{report['cpu_count']} CPUs",
        "",
        f"{'phase':<16}{'requests':>10}{'req/s':>10}{'errors':>8}"
        f"{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}{'max ms':>9}{'cycles':>8}",
    ]
    rows = [("status (raw)", report["status"]), ("health (raw)", report["health"])]
    if report.get("wrk"):
        rows.append(("status (wrk)", report["wrk"]))

    def cell(value: Any) -> str:
        return f"{value:9.3f}" if isinstance(value, (int, float)) else f"{'n/a':>9}"

    for name, r in rows:
        lines.append(
            f"{name:<16}{r['requests'] or 0:>10}{r['requests_per_s'] or 0:>10.0f}"
            f"{r['errors']:>8}{cell(r.get('p50_ms'))}{cell(r.get('p90_ms'))}"
            f"{cell(r.get('p99_ms'))}{cell(r.get('max_ms'))}{r['cycles_completed']:>8}"
        )
    ratio = report["ratio"]
    lines.append(
        f"{'ratio st/health':<44}{cell(ratio['p50_ms'])}{cell(ratio['p90_ms'])}"
        f"{cell(ratio['p99_ms'])}{cell(ratio['max_ms'])}"
    )
    c = report["cycles"]
    lines += [
        "",
        f"cycles: {c['completed']} completed ({c['per_minute']:g}/min), {c['faulted']} faulted, "
        f"decisions {c['decisions']}",
    ]
    if report.get("wrk") is None:
        lines.append("wrk: not installed (or disabled); raw-client figures only")
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def _cmd_bench_status(args: argparse.Namespace) -> int:
    report = bench_status(
        duration_s=args.duration,
        connections=args.connections,
        time_scale=args.time_scale,
        seed=args.seed,
        use_wrk=not args.no_wrk,
    )
    if args.json:
        sys.stdout.write(json.dumps(report, indent=2, allow_nan=False) + "\n")
    else:
        print(format_bench_status(report))
    return EXIT_OK


def add_bench_status_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``status [--duration S] [--connections N] [--time-scale F] [--json]`` to ``bench``."""
    p = sub.add_parser(
        "status",
        help="latency of GET /api/v1/status while cycles run back to back",
        description="Start `cellctl sim` on a free port with a temporary database, run cycles "
        "back to back, and load /api/v1/status, then /api/v1/health (baseline), from a "
        "separate raw-socket HTTP/1.1 keep-alive client process; then wrk against /status "
        "if installed. Each phase lasts --duration seconds. See docs/benchmarks.md.",
    )
    p.add_argument(
        "--duration",
        type=positive_float(),
        default=DEFAULT_DURATION_S,
        metavar="S",
        help=f"seconds per phase (default {DEFAULT_DURATION_S:g})",
    )
    p.add_argument(
        "--connections",
        type=int_at_least(1),
        default=DEFAULT_CONNECTIONS,
        metavar="N",
        help=f"keep-alive connections (default {DEFAULT_CONNECTIONS})",
    )
    p.add_argument(
        "--time-scale",
        type=positive_float(),
        default=DEFAULT_TIME_SCALE,
        metavar="F",
        help=f"simulated motion F times faster than real time (default {DEFAULT_TIME_SCALE:g})",
    )
    p.add_argument("--seed", type=int, default=0, metavar="N", help="world seed (default 0)")
    p.add_argument("--no-wrk", action="store_true", help="skip the wrk phase")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(handler=_cmd_bench_status)


def _load_worker_main(argv: list[str]) -> int:
    port, path, connections, duration_s, max_requests = argv
    result = run_load(
        int(port),
        path,
        connections=int(connections),
        duration_s=float(duration_s),
        max_requests=int(max_requests),
    )
    sys.stdout.write(json.dumps(result, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "--load-worker":
        sys.exit(_load_worker_main(sys.argv[2:]))
    sys.exit("usage: python -m cellctl.service.bench_status --load-worker PORT PATH N S MAX")
