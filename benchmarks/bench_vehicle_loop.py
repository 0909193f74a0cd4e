"""Ten vehicles against one live server: sample pushes at 5 Hz and prior patches every 2 s.

Server: `api.app:create_app` on the embedded defaults (SQLite in a temporary data dir, the
bundled sample scene registered at start-up), one uvicorn process with one worker in a
subprocess on a free 127.0.0.1 port. Each of VEHICLES vehicles has its own mission on the
sample scene and drives a straight path through the scene centre (vehicle i at i·180°/10,
from one side to the other, INSET_M from the edges) once in the run. Every vehicle, on two
keep-alive connections of its own:

- at TICK_HZ posts a JSON batch (`POST /missions/{m}/samples`) of SAMPLES_PER_BATCH cells
  drawn from the disc of SENSOR_M around it; cost = the class cost of the cell in the bundled
  label mask × log-normal noise, range_m = distance to the vehicle (batch ids are unique, so
  no batch is a duplicate). A late tick is sent as soon as the previous post returns;
- every PATCH_EVERY_S pulls its prior patch (`GET /missions/{m}/prior?x&y&radius=75
  &format=npy`) at its current position, checked to load as a (3, rows, cols) array.

Vehicles start staggered over one tick. Nothing new is sent after --duration seconds.
Server RSS (VmRSS) is read every RSS_EVERY_S; the block and tile cache bytes from /metrics
at start and end, to tell cache fill from other growth; memory counts as flat when it grows
by at most FLAT_MIB over the second half of the run (the cache fill included). Latencies are
client-side, send to last byte. References: the targets (patch p99 ≤ 100 ms, the 50
batches/s offered, every sample sent received) and the tick period (200 ms) for a post.

Run: .venv/bin/python benchmarks/bench_vehicle_loop.py [--duration 120] [--profile FILE]
(--profile writes py-spy raw stacks of the server during the loop).
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import math
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ingest import NOISE_SIGMA, class_costs
from common import print_table
from live import HOST, Server, cache_stats, cpu_seconds, mollsvc_server, py_spy, rss_mb

from mollsvc.sample import sample_scene
from tiles.grid import GridSpec
from tiles.store import SceneStore

VEHICLES = 10
TICK_HZ = 5.0
PATCH_EVERY_S = 2.0
PATCH_RADIUS_M = 75.0
SAMPLES_PER_BATCH = 2_000
SENSOR_M = 15.0
INSET_M = 40.0
RSS_EVERY_S = 2.0
DURATION_S = 120.0
TARGET_PATCH_P99_MS = 100.0
# RSS growth (MiB) over the second half of a run that still counts as flat: the first
# minute grows each thread's malloc arena and the caches once (~80-140 MiB here)
FLAT_MIB = 32.0

Row = tuple[str, str, str, str]


@dataclass
class Drive:
    """A straight drive from `start` to `end` (x, y metres, scene CRS) over `seconds`."""

    start: tuple[float, float]
    end: tuple[float, float]
    seconds: float

    def at(self, t: float) -> tuple[float, float]:
        f = min(max(t / self.seconds, 0.0), 1.0)
        return (
            self.start[0] + f * (self.end[0] - self.start[0]),
            self.start[1] + f * (self.end[1] - self.start[1]),
        )


def drives(grid: GridSpec, n: int, seconds: float) -> list[Drive]:
    """`n` chords through the scene centre at angles i·π/n, INSET_M inside the edges."""
    left, bottom, right, top = grid.bounds
    cx, cy = (left + right) / 2, (bottom + top) / 2
    half_w, half_h = (right - left) / 2 - INSET_M, (top - bottom) / 2 - INSET_M
    out = []
    for i in range(n):
        dx, dy = math.cos(math.pi * i / n), math.sin(math.pi * i / n)
        reach = min(half_w / abs(dx) if dx else math.inf, half_h / abs(dy) if dy else math.inf)
        start, end = (cx - reach * dx, cy - reach * dy), (cx + reach * dx, cy + reach * dy)
        out.append(Drive(start, end, seconds))
    return out


class Perception:
    """Simulated perception on the sample scene: a batch of cells around the vehicle."""

    def __init__(self, grid: GridSpec, cost_map: np.ndarray, seed: int) -> None:
        self.grid, self.cost_map = grid, cost_map
        self.rng = np.random.default_rng(seed)
        reach = int(np.ceil(SENSOR_M / grid.resolution)) + 1
        self.d_row, self.d_col = np.mgrid[-reach : reach + 1, -reach : reach + 1].reshape(2, -1)

    def batch(self, batch_id: str, vx: float, vy: float) -> bytes:
        """The JSON body of one tick at (vx, vy): rows [x, y, cost, range_m]."""
        grid = self.grid
        row0, col0 = (int(v[0]) for v in grid.xy_to_rowcol(np.array([vx]), np.array([vy])))
        rows, cols = row0 + self.d_row, col0 + self.d_col
        x, y = grid.rowcol_to_xy(rows, cols)
        range_m = np.hypot(x - vx, y - vy)
        near = np.flatnonzero((range_m <= SENSOR_M) & grid.contains(rows, cols))
        pick = self.rng.choice(near, SAMPLES_PER_BATCH, replace=False)
        noise = self.rng.lognormal(0.0, NOISE_SIGMA, SAMPLES_PER_BATCH)
        cost = self.cost_map[rows[pick], cols[pick]] * noise
        samples = np.column_stack([x[pick], y[pick], cost.round(2), range_m[pick].round(3)])
        body = {"batch_id": batch_id, "vehicle": {"x": vx, "y": vy}, "samples": samples.tolist()}
        return json.dumps(body).encode()


@dataclass
class Log:
    """What one vehicle saw: post and patch latencies (s), samples sent and received,
    failures, and how late its last tick went out (s)."""

    post_s: list[float] = field(default_factory=list)
    patch_s: list[float] = field(default_factory=list)
    sent: int = 0
    received: int = 0
    duplicates: int = 0
    failures: dict[str, int] = field(default_factory=dict)
    lag_s: float = 0.0

    def fail(self, what: str) -> None:
        self.failures[what] = self.failures.get(what, 0) + 1


def _request(
    conn: http.client.HTTPConnection, method: str, path: str, body: bytes | None = None
) -> tuple[float, int, dict[str, str], bytes]:
    headers = {"Content-Type": "application/json"} if body is not None else {}
    t0 = time.perf_counter()
    conn.request(method, path, body, headers)
    resp = conn.getresponse()
    data = resp.read()
    return time.perf_counter() - t0, resp.status, dict(resp.getheaders()), data


def drive(
    port: int, mission: str, path: Drive, perception: Perception, t0: float, log: Log
) -> None:
    """Post one batch per tick from t0 until t0 + path.seconds."""
    conn = http.client.HTTPConnection(HOST, port, timeout=30)
    for k in range(int(path.seconds * TICK_HZ)):
        due = t0 + k / TICK_HZ
        now = time.perf_counter()
        if now >= t0 + path.seconds:
            break
        if due > now:
            time.sleep(due - now)
        log.lag_s = max(time.perf_counter() - due, 0.0)
        body = perception.batch(f"{mission}-{k:05d}", *path.at(k / TICK_HZ))
        log.sent += SAMPLES_PER_BATCH
        try:
            seconds, status, _, data = _request(conn, "POST", f"/missions/{mission}/samples", body)
        except (OSError, http.client.HTTPException) as exc:
            log.fail(f"post {type(exc).__name__}")
            conn.close()
            conn = http.client.HTTPConnection(HOST, port, timeout=30)
            continue
        log.post_s.append(seconds)
        if status != 200:
            log.fail(f"post {status}")
            continue
        result = json.loads(data)
        if result["duplicate"]:
            log.duplicates += 1
        else:
            log.received += result["received"]
    conn.close()


def pull_patches(port: int, mission: str, path: Drive, t0: float, log: Log) -> None:
    """Pull the prior patch at the vehicle's position every PATCH_EVERY_S until the end."""
    conn = http.client.HTTPConnection(HOST, port, timeout=30)
    for j in range(int(path.seconds / PATCH_EVERY_S) + 1):
        due = t0 + j * PATCH_EVERY_S
        if due >= t0 + path.seconds:
            break
        time.sleep(max(due - time.perf_counter(), 0.0))
        x, y = path.at(time.perf_counter() - t0)
        query = f"x={x:.2f}&y={y:.2f}&radius={PATCH_RADIUS_M:g}&format=npy"
        try:
            seconds, status, _, data = _request(conn, "GET", f"/missions/{mission}/prior?{query}")
        except (OSError, http.client.HTTPException) as exc:
            log.fail(f"patch {type(exc).__name__}")
            conn.close()
            conn = http.client.HTTPConnection(HOST, port, timeout=30)
            continue
        log.patch_s.append(seconds)
        if status != 200:
            log.fail(f"patch {status}")
            continue
        patch = np.load(io.BytesIO(data), allow_pickle=False)
        if patch.ndim != 3 or patch.shape[0] != 3:
            log.fail(f"patch shape {patch.shape}")
    conn.close()


def watch_rss(pid: int, stop: threading.Event, out: list[tuple[float, float]]) -> None:
    """(seconds since start, VmRSS MiB) of `pid` every RSS_EVERY_S until `stop`."""
    start = time.perf_counter()
    while True:
        out.append((time.perf_counter() - start, rss_mb(pid)))
        if stop.wait(RSS_EVERY_S):
            return


def cache_mib(server: Server) -> float:
    stats = cache_stats(server)
    return (stats["blocks", "bytes"] + stats["tiles", "bytes"]) / 2**20


def run(server: Server, data_dir: Path, duration: float, profile: Path | None) -> list[Row]:
    sample = sample_scene()
    grid = SceneStore(data_dir).open(sample.name).grid
    cost_map = class_costs(sample)
    if cost_map.shape != (grid.height, grid.width):
        raise ValueError(f"label mask {cost_map.shape} is not the scene grid")
    body = json.dumps({"scene": sample.name}).encode()
    missions = [
        json.loads(server.request("POST", "/missions", body))["id"] for _ in range(VEHICLES)
    ]
    routes = drives(grid, VEHICLES, duration)
    logs = [Log() for _ in range(VEHICLES)]
    rss: list[tuple[float, float]] = []
    stop = threading.Event()
    caches_start = cache_mib(server)
    watcher = threading.Thread(target=watch_rss, args=(server.pid, stop, rss))
    watcher.start()
    threads = []
    t0 = time.perf_counter() + 0.5
    for i, (mission, route, log) in enumerate(zip(missions, routes, logs, strict=True)):
        start = t0 + i / (VEHICLES * TICK_HZ)
        perception = Perception(grid, cost_map, seed=i)
        threads.append(
            threading.Thread(
                target=drive, args=(server.port, mission, route, perception, start, log)
            )
        )
        threads.append(
            threading.Thread(target=pull_patches, args=(server.port, mission, route, start, log))
        )
    cpu0, client0 = cpu_seconds(server.pid), time.process_time()
    with py_spy(server.pid, profile, duration + 10):
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    elapsed = time.perf_counter() - t0
    cores = ((cpu_seconds(server.pid) - cpu0) / elapsed, (time.process_time() - client0) / elapsed)
    stop.set()
    watcher.join()
    return rows_for(logs, rss, (caches_start, cache_mib(server)), elapsed, cores)


def rows_for(
    logs: list[Log],
    rss: list[tuple[float, float]],
    caches: tuple[float, float],
    elapsed: float,
    cores: tuple[float, float],
) -> list[Row]:
    """The table: rates and latencies against targets, samples, failures, RSS, CPU;
    `caches` are the cache MiB at start and end, `cores` the server's and clients' CPU."""
    post = np.concatenate([log.post_s for log in logs]) * 1e3
    patch = np.concatenate([log.patch_s for log in logs]) * 1e3
    sent, received = sum(log.sent for log in logs), sum(log.received for log in logs)
    failures: dict[str, int] = {}
    for log in logs:
        for what, n in log.failures.items():
            failures[what] = failures.get(what, 0) + n
    offered, achieved = VEHICLES * TICK_HZ, len(post) / elapsed
    tick_ms = 1e3 / TICK_HZ
    times, mib = (np.array(v) for v in zip(*rss, strict=True))
    second_half = mib[-1] - mib[np.searchsorted(times, times[-1] / 2)]
    beyond = (mib[-1] - caches[1]) - (mib[0] - caches[0])
    timeline = " ".join(f"{m:.0f}" for m in mib[:: round(20 / RSS_EVERY_S)])
    post_ms = {q: float(np.percentile(post, q)) for q in (50, 99)}
    patch_ms = {q: float(np.percentile(patch, q)) for q in (50, 99)}
    flat = "flat" if abs(second_half) <= FLAT_MIB else "GROWING"
    return [
        against("batches/s, all vehicles", achieved, offered, "offered"),
        against("post p50 ms", post_ms[50], tick_ms, "tick"),
        against("post p99 ms", post_ms[99], tick_ms, "tick"),
        ("post max ms", f"{post.max():.0f}", "", ""),
        ("last tick sent behind schedule, s", f"{max(log.lag_s for log in logs):.1f}", "0", ""),
        ("patch p50 ms", f"{patch_ms[50]:.1f}", "", ""),
        against("patch p99 ms", patch_ms[99], TARGET_PATCH_P99_MS, "target"),
        ("patches pulled", f"{len(patch)}", "", ""),
        against("samples received (non-duplicate batches)", received, sent, "sent", ","),
        ("duplicate batches", f"{sum(log.duplicates for log in logs)}", "0", ""),
        ("failed requests", ", ".join(f"{k}: {v}" for k, v in failures.items()) or "0", "0", ""),
        (
            "server RSS start / max / end, MiB",
            f"{mib[0]:.0f} / {mib.max():.0f} / {mib[-1]:.0f}",
            "",
            "",
        ),
        ("server RSS every 20 s, MiB", timeline, "", ""),
        ("block + tile caches start → end, MiB", f"{caches[0]:.0f} → {caches[1]:.0f}", "", ""),
        ("RSS growth beyond the caches', whole run, MiB", f"{beyond:+.0f}", "", ""),
        (
            "RSS change over the second half, MiB",
            f"{second_half:+.0f}",
            f"±{FLAT_MIB:g} (flat)",
            flat,
        ),
        ("server CPU, cores", f"{cores[0]:.2f}", f"{os.cpu_count()} (machine)", ""),
        ("load generator CPU, cores", f"{cores[1]:.2f}", "", ""),
    ]


def against(case: str, ours: float, ref: float, what: str, fmt: str = ".1f") -> Row:
    """A row of ours against a reference value, ratio = ours ÷ reference."""
    return case, f"{ours:{fmt}}", f"{ref:{fmt}} ({what})", f"{ours / ref:.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=DURATION_S, help="seconds (120)")
    parser.add_argument("--profile", type=Path, help="py-spy raw stacks of the server here")
    args = parser.parse_args()
    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "data"
        with mollsvc_server(data_dir) as server:
            rows = run(server, data_dir, args.duration, args.profile)
    print_table(
        f"Vehicle loop: {VEHICLES} vehicles × (one {SAMPLES_PER_BATCH:,}-sample JSON batch at "
        f"{TICK_HZ:g} Hz + one {PATCH_RADIUS_M:g} m npy patch every {PATCH_EVERY_S:g} s), "
        f"{args.duration:g} s, one uvicorn worker on SQLite; load average at start "
        f"{load:.1f} on {os.cpu_count()} cores; ratio = ours ÷ reference",
        rows,
    )


if __name__ == "__main__":
    main()
