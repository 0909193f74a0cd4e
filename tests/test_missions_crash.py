"""Crash safety of ingest: a client killed with SIGKILL at a random moment leaves exactly the
batches it was told were applied — or those plus the one in flight — and nothing half-done.

A worker process (tests/crash_ingest_worker.py) ingests numbered batches into a mission and
prints "ACK <batch_id>" after each `ingest` returns. The test kills it at random times, then
with a fresh `MissionService` checks the applied batch ids, that the stored statistics equal
a rebuild from the ledger (`verify`) and a from-scratch reference of the applied batches, and
that retrying every unacknowledged batch ends exactly where one clean run of all batches
ends (nothing counted twice). Over SQLite (WAL, synchronous=FULL) and PostgreSQL.

Most trials fork the worker from a pre-imported server (a fork instead of a 2 s Python
start-up); one per store is a freshly started process.
"""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from crash_ingest_worker import batch_id, load_batches
from missions_helpers import (
    DECODE_RTOL,
    HYPER,
    Grid,
    assert_same_rows,
    assert_same_stats,
    assert_stats_close,
    feature_raster,
    random_log,
    reference_examples,
    reference_from_ledger,
)

from mollsvc.service.missions import MissionService
from mollsvc.store import MissionStore
from tiles.store import SceneStore

WORKER = Path(__file__).with_name("crash_ingest_worker.py")
REPO = Path(__file__).resolve().parents[1]
N_BATCHES = 20
FORKED_TRIALS = 16
LINE_TIMEOUT_S = 60.0


def worker_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    # one BLAS/OpenMP thread: nothing but the main thread exists when the server forks
    env.update(OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


class Lines:
    """stdout of a process as a queue of lines, read by a thread (so reads can time out)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.queue: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._pump, args=(proc.stdout,), daemon=True).start()

    def _pump(self, stream) -> None:
        for line in stream:
            self.queue.put(line.rstrip("\n"))
        self.queue.put(None)

    def next(self) -> str:
        line = self.queue.get(timeout=LINE_TIMEOUT_S)
        if line is None:
            raise AssertionError("worker output ended unexpectedly")
        return line


@pytest.fixture(scope="module")
def fork_server():
    proc = subprocess.Popen(
        [sys.executable, str(WORKER), "--serve"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=worker_env(),
        cwd=REPO,
    )
    lines = Lines(proc)
    assert lines.next() == "READY"
    yield proc, lines
    proc.stdin.close()
    proc.wait(timeout=30)


@pytest.fixture(scope="module")
def crash_log(mission_scene, tmp_path_factory):
    """(npz path, the log, batch starts): 20 batches of 150–450 samples on a 40×40-cell patch,
    so later batches replace, average and ignore earlier examples."""
    _, scene = mission_scene
    grid = Grid.of(scene)
    rng = np.random.default_rng(31)
    sizes = rng.integers(150, 450, N_BATCHES)
    log = random_log(grid, int(sizes.sum()), seed=32, rows=(60, 100), cols=(150, 190))
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    path = tmp_path_factory.mktemp("crash-log") / "batches.npz"
    np.savez(path, x=log.x, y=log.y, cost=log.cost, range_m=log.range_m, starts=starts)
    return path, log, starts


def kill_trial(lines: Lines, pid: int, wait_acks: int, delay_s: float) -> tuple[list[str], int]:
    """Wait for `wait_acks` acknowledgements, sleep, SIGKILL `pid`; return every ACKed id and
    the exit status reported by the server."""
    acks: list[str] = []
    status = None
    while len(acks) < wait_acks:
        line = lines.next()
        if line.startswith("EXIT"):
            status = int(line.split()[2])
            break
        assert line.startswith("ACK "), line
        acks.append(line.split()[1])
    if status is None:
        time.sleep(delay_s)
        with contextlib.suppress(ProcessLookupError):  # it finished and was reaped first
            os.kill(pid, signal.SIGKILL)
        while True:
            line = lines.next()
            if line.startswith("EXIT"):
                status = int(line.split()[2])
                break
            assert line.startswith("ACK "), line
            acks.append(line.split()[1])
    return acks, status


def check_after_crash(data_dir, url, mission_id, acks, batches, features, grid, log, starts):
    """The state a fresh service finds, then the client's retry. Returns whether the batch in
    flight at the kill had been applied."""
    all_ids = [batch_id(i) for i in range(len(batches))]
    assert acks == all_ids[: len(acks)], "batches are acknowledged in order"
    fresh = MissionService(SceneStore(data_dir), MissionStore(url))
    applied = fresh.missions.batch_ids(mission_id)
    in_flight = set(all_ids[len(acks) : len(acks) + 1])
    assert applied in (set(acks), set(acks) | in_flight), (sorted(applied), acks)
    assert fresh.verify(mission_id), "stored statistics must equal a rebuild from the ledger"
    # and they are exactly the applied prefix of the log, nothing partial
    n_applied = len(applied)
    end = int(starts[n_applied]) if n_applied < len(starts) else len(log)
    expected = reference_examples(
        grid, log.take(slice(0, end)), HYPER.max_range_m, HYPER.range_bucket_m
    )
    record = fresh.missions.get(mission_id)
    assert record.n_batches == n_applied
    if expected:
        assert_stats_close(record.stats, reference_from_ledger(features, expected), DECODE_RTOL)
    else:
        assert record.stats.n == 0
    # the client retries everything it has no acknowledgement for
    for i in range(len(acks), len(batches)):
        result = fresh.ingest(mission_id, batches[i])
        assert result.duplicate == (batches[i].batch_id in applied)
    return bool(applied - set(acks))


@pytest.fixture
def clean_run(mission_scene, store_url, crash_log):
    """All batches ingested in one process on a new mission: (service, mission, per-batch s)."""
    data_dir, scene = mission_scene
    path, _, _ = crash_log
    service = MissionService(SceneStore(data_dir), MissionStore(store_url))
    mission = service.create_mission(scene.name, HYPER).id
    batches = load_batches(str(path))
    start = time.perf_counter()
    for b in batches:
        service.ingest(mission, b)
    return service, mission, (time.perf_counter() - start) / len(batches)


def assert_same_as_clean(missions: MissionStore, mission_id: str, clean_id: str) -> None:
    """The mission ends where the clean run ended: statistics, ledger, batches."""
    assert_same_stats(missions.get(mission_id).stats, missions.get(clean_id).stats)
    assert_same_rows(missions.all_rows(mission_id), missions.all_rows(clean_id))
    assert missions.batch_ids(mission_id) == {batch_id(i) for i in range(N_BATCHES)}
    assert missions.get(mission_id).n_batches == N_BATCHES


def test_sigkill_at_random_moments_loses_nothing_acknowledged_and_counts_nothing_twice(
    mission_scene, store_url, crash_log, clean_run, fork_server
):
    data_dir, scene = mission_scene
    path, log, starts = crash_log
    grid = Grid.of(scene)
    features = feature_raster(scene, scene.manifest["default_feature_set"])
    clean_service, clean_id, per_batch_s = clean_run
    batches = load_batches(str(path))
    expected = reference_examples(grid, log, HYPER.max_range_m, HYPER.range_bucket_m)
    clean_stats = clean_service.missions.get(clean_id).stats
    assert_stats_close(clean_stats, reference_from_ledger(features, expected), DECODE_RTOL)
    proc, lines = fork_server
    rng = np.random.default_rng(41 if store_url.startswith("sqlite") else 42)
    killed = in_flight_applied = 0
    for trial in range(FORKED_TRIALS):
        mission_id = clean_service.create_mission(scene.name, HYPER).id
        proc.stdin.write(f"RUN {data_dir} {store_url} {mission_id} {path}\n")
        proc.stdin.flush()
        first = lines.next()
        assert first.startswith("CHILD "), first
        wait_acks = int(rng.integers(0, N_BATCHES))
        delay = float(rng.uniform(0.0, 1.5 * per_batch_s))
        acks, status = kill_trial(lines, int(first.split()[1]), wait_acks, delay)
        if os.WIFSIGNALED(status):
            assert os.WTERMSIG(status) == signal.SIGKILL
            killed += 1
        else:
            assert os.WEXITSTATUS(status) == 0 and len(acks) == N_BATCHES, (trial, status)
        in_flight_applied += check_after_crash(
            data_dir, store_url, mission_id, acks, batches, features, grid, log, starts
        )
        assert_same_as_clean(clean_service.missions, mission_id, clean_id)
    print(
        f"\ncrash trials ({store_url.split(':')[0]}): {FORKED_TRIALS}, killed mid-run {killed}, "
        f"in-flight batch committed but unacknowledged {in_flight_applied}, "
        f"{per_batch_s * 1e3:.1f} ms per batch"
    )
    assert killed >= FORKED_TRIALS // 2


def test_a_freshly_started_worker_killed_mid_run_recovers_the_same_way(
    mission_scene, store_url, crash_log, clean_run
):
    data_dir, scene = mission_scene
    path, log, starts = crash_log
    clean_service, clean_id, per_batch_s = clean_run
    mission_id = clean_service.create_mission(scene.name, HYPER).id
    proc = subprocess.Popen(
        [sys.executable, str(WORKER), str(data_dir), store_url, mission_id, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        env=worker_env(),
        cwd=REPO,
    )
    lines = Lines(proc)
    acks = []
    while len(acks) < N_BATCHES // 2:
        line = lines.next()
        assert line.startswith("ACK "), line
        acks.append(line.split()[1])
    time.sleep(0.4 * per_batch_s)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    while (line := lines.queue.get(timeout=LINE_TIMEOUT_S)) is not None:
        acks.append(line.split()[1])
    features = feature_raster(scene, scene.manifest["default_feature_set"])
    batches = load_batches(str(path))
    check_after_crash(
        data_dir, store_url, mission_id, acks, batches, features, Grid.of(scene), log, starts
    )
    assert_same_as_clean(clean_service.missions, mission_id, clean_id)
