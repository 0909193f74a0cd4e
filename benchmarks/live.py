"""Live-server helpers for the HTTP benchmarks: uvicorn in a subprocess on a free loopback
port, a bounded keep-alive load generator, server RSS and /metrics readings, py-spy.

Every server listens on 127.0.0.1 only and runs one uvicorn process with one worker; every
load loop stops at a request count and a deadline, whichever comes first.
"""

from __future__ import annotations

import http.client
import itertools
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
PY_SPY = Path(sys.executable).with_name("py-spy")


def free_port() -> int:
    """A TCP port on loopback that nothing listens on right now."""
    with socket.socket() as sock:
        sock.bind((HOST, 0))
        return sock.getsockname()[1]


def rss_mb(pid: int) -> float:
    """Resident memory (VmRSS) of process `pid`, MiB."""
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"^VmRSS:\s+(\d+) kB", status, re.M).group(1)) / 1024


def cpu_seconds(pid: int) -> float:
    """CPU time (user + system, all threads) process `pid` has used so far, s."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class Server:
    """A uvicorn subprocess serving on HOST:port."""

    process: subprocess.Popen
    port: int
    log: Path

    @property
    def pid(self) -> int:
        return self.process.pid

    def get(self, path: str) -> tuple[int, dict[str, str], bytes]:
        """(status, headers, body) of one GET on a fresh connection."""
        conn = http.client.HTTPConnection(HOST, self.port, timeout=60)
        try:
            conn.request("GET", path)
            resp = conn.getresponse()
            return resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read()
        finally:
            conn.close()

    def request(self, method: str, path: str, body: bytes | None = None) -> bytes:
        """The body of one request with a JSON body; raises unless the status is 2xx."""
        conn = http.client.HTTPConnection(HOST, self.port, timeout=60)
        try:
            conn.request(method, path, body, {"Content-Type": "application/json"})
            resp = conn.getresponse()
            data = resp.read()
        finally:
            conn.close()
        if not 200 <= resp.status < 300:
            raise RuntimeError(f"{method} {path}: {resp.status} {data[:300]!r}")
        return data


@contextmanager
def uvicorn_server(
    app: str, env: dict[str, str], *, factory: bool = False, timeout_s: float = 300.0
) -> Iterator[Server]:
    """`uvicorn app` (module:attribute) in a subprocess on a free loopback port, one worker,
    no access log; yields once GET /healthz answers 200, stops the process afterwards."""
    port = free_port()
    log = Path(tempfile.mkstemp(prefix="bench-server-", suffix=".log")[1])
    cmd = [sys.executable, "-m", "uvicorn", app, "--host", HOST, "--port", str(port)]
    cmd += ["--workers", "1", "--log-level", "warning", "--no-access-log"]
    if factory:
        cmd.append("--factory")
    # the parent's MOLLSVC_* settings (tokens, database) must not leak into the server
    clean = {k: v for k, v in os.environ.items() if not k.startswith("MOLLSVC_")}
    with log.open("wb") as out:
        process = subprocess.Popen(cmd, cwd=REPO, env={**clean, **env}, stdout=out, stderr=out)
    server = Server(process, port, log)
    try:
        _wait_ready(server, timeout_s)
        yield server
    finally:
        process.terminate()
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log.unlink(missing_ok=True)


def _wait_ready(server: Server, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.process.poll() is not None:
            raise RuntimeError(f"server exited ({server.process.returncode}):\n{_tail(server)}")
        try:
            if server.get("/healthz")[0] == 200:
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"server not ready after {timeout_s:g} s:\n{_tail(server)}")


def _tail(server: Server) -> str:
    return "\n".join(server.log.read_text(errors="replace").splitlines()[-30:])


def mollsvc_server(data_dir: Path, **settings: object) -> AbstractContextManager[Server]:
    """Our app (`api.app:create_app`, settings from MOLLSVC_* variables) on `data_dir`."""
    env = {"MOLLSVC_DATA_DIR": str(data_dir)}
    env.update({f"MOLLSVC_{k.upper()}": str(v).lower() for k, v in settings.items()})
    return uvicorn_server("api.app:create_app", env, factory=True)


def cache_stats(server: Server) -> dict[tuple[str, str], float]:
    """(cache, hit|miss|eviction|bytes) → value from our server's Prometheus /metrics."""
    status, _, body = server.get("/metrics")
    if status != 200:
        raise RuntimeError(f"/metrics answered {status}")
    stats = {}
    pattern = r'^mollsvc_cache_(?:events_total|bytes)\{cache="(\w+)"(?:,outcome="(\w+)")?\} (\S+)$'
    for cache, outcome, value in re.findall(pattern, body.decode(), re.M):
        stats[cache, outcome or "bytes"] = float(value)
    return stats


@dataclass
class Call:
    """One request's outcome: wall time (s, send to last body byte), status, whether the
    body passed the check, and the response's ETag."""

    path: str
    seconds: float
    status: int
    ok: bool
    etag: str | None


@dataclass
class LoadResult:
    """Calls of one bounded load run, its wall time (s), connection errors by kind, and
    the CPU time (s) the server and this process (the clients) used meanwhile."""

    calls: list[Call]
    elapsed: float
    errors: Counter = field(default_factory=Counter)
    server_cpu: float = float("nan")
    client_cpu: float = float("nan")

    @property
    def rate(self) -> float:
        return len(self.calls) / self.elapsed

    def ms(self, q: float) -> float:
        return float(np.percentile([c.seconds for c in self.calls], q)) * 1e3

    def statuses(self) -> Counter:
        return Counter(c.status for c in self.calls)

    def failed(self, status: int = 200) -> int:
        """Calls that did not answer `status` with a body that passed the check, plus
        connection errors."""
        bad = sum(1 for c in self.calls if c.status != status or not c.ok)
        return bad + sum(self.errors.values())


def run_load(
    server: Server,
    requests: Sequence[tuple[str, dict[str, str]]],
    *,
    threads: int,
    max_seconds: float,
    check: Callable[[int, dict[str, str], bytes], bool],
) -> LoadResult:
    """GET each (path, headers) of `requests` once, in order, from `threads` keep-alive
    connections, stopping early at `max_seconds`; `check(status, headers, body)` says
    whether a response is what was asked for."""
    port = server.port
    index = itertools.count()  # next() on a count is atomic under the GIL
    calls: list[Call] = []
    errors: Counter = Counter()
    lock = threading.Lock()
    server_cpu, client_cpu = cpu_seconds(server.pid), time.process_time()
    start = time.perf_counter()
    deadline = start + max_seconds

    def worker() -> None:
        conn = http.client.HTTPConnection(HOST, port, timeout=60)
        mine = []
        while (i := next(index)) < len(requests) and time.perf_counter() < deadline:
            path, headers = requests[i]
            t0 = time.perf_counter()
            try:
                conn.request("GET", path, headers=headers)
                resp = conn.getresponse()
                body = resp.read()
            except (OSError, http.client.HTTPException) as exc:
                with lock:
                    errors[type(exc).__name__] += 1
                conn.close()
                conn = http.client.HTTPConnection(HOST, port, timeout=60)
                continue
            seconds = time.perf_counter() - t0
            got = {k.lower(): v for k, v in resp.getheaders()}
            ok = check(resp.status, got, body)
            mine.append(Call(path, seconds, resp.status, ok, got.get("etag")))
        conn.close()
        with lock:
            calls.extend(mine)

    pool = [threading.Thread(target=worker) for _ in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    elapsed = time.perf_counter() - start
    server_cpu = cpu_seconds(server.pid) - server_cpu
    return LoadResult(calls, elapsed, errors, server_cpu, time.process_time() - client_cpu)


@contextmanager
def py_spy(pid: int, out: Path | None, seconds: float) -> Iterator[None]:
    """py-spy record (raw collapsed stacks, 100 Hz, active threads, without pausing the
    process) of `pid` into `out` while the block runs, at most `seconds`; nothing when
    `out` is None."""
    if out is None:
        yield
        return
    cmd = [str(PY_SPY), "record", "--pid", str(pid), "-f", "raw", "-o", str(out)]
    cmd += ["-r", "100", "-d", str(max(1, round(seconds))), "--nonblocking"]
    spy = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        yield
    finally:
        if spy.poll() is None:
            spy.send_signal(signal.SIGINT)  # py-spy writes what it has on Ctrl-C
        spy.wait(60)
        if spy.returncode != 0:
            print(f"py-spy failed: {spy.stderr.read().decode(errors='replace')}", file=sys.stderr)
