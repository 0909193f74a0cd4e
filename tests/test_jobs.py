"""The job queue: embedded and separate worker processes, retries, dead workers, restarts.

Two backends: Huey on SQLite with the SQLite mission database (the embedded defaults), and
Huey on Redis with PostgreSQL (production; needs MOLLSVC_TEST_REDIS_URL and
MOLLSVC_TEST_POSTGRES_URL, which CI sets — skipped with a reason elsewhere).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import rasterio
from missions_helpers import POSTGRES_ENV, postgres_base_url, postgres_schema
from rasterio.windows import Window

from mollsvc.errors import InvalidParameters
from mollsvc.service.missions import MissionService
from mollsvc.service.predictions import write_prediction_tif
from mollsvc.service.scenes import register_sample_scene
from workers import jobs as job_kinds
from workers.queue import JobQueue, UnknownJobKind
from workers.settings import WorkerSettings

REDIS_ENV = "MOLLSVC_TEST_REDIS_URL"
LEASE_S = 1.5


@pytest.fixture(params=["sqlite", "redis+postgres"])
def settings(request: pytest.FixtureRequest, tmp_path: Path) -> WorkerSettings:
    """Settings of a fresh deployment (data dir, database, queue) on one backend."""
    values = {"data_dir": tmp_path / "data", "job_lease_s": LEASE_S, "cache_mb": 64}
    if request.param == "sqlite":
        yield WorkerSettings(**values)
        return
    redis_url = os.environ.get(REDIS_ENV)
    pg_url = postgres_base_url()
    if not (redis_url and pg_url):
        pytest.skip(
            f"{REDIS_ENV} and {POSTGRES_ENV} not set: the production queue tests need Redis "
            "and PostgreSQL servers (CI sets both)"
        )
    with postgres_schema(pg_url) as url:
        values.update(
            queue_url=redis_url, queue_name=f"mollsvc-test-{uuid.uuid4().hex[:8]}", database_url=url
        )
        yield WorkerSettings(**values)
        JobQueue(WorkerSettings(**values)).huey.flush()


def _env(settings: WorkerSettings) -> dict[str, str]:
    env = dict(os.environ)
    env.update(
        MOLLSVC_DATA_DIR=str(settings.data_dir),
        MOLLSVC_JOB_LEASE_S=str(settings.job_lease_s),
        MOLLSVC_QUEUE_NAME=settings.queue_name,
        MOLLSVC_CACHE_MB="64",
    )
    for key, value in (
        ("MOLLSVC_QUEUE_URL", settings.queue_url),
        ("MOLLSVC_DATABASE_URL", settings.database_url),
    ):
        if value:
            env[key] = value
        else:
            env.pop(key, None)
    return env


def start_worker(settings: WorkerSettings, threads: int = 1) -> subprocess.Popen:
    """A separate `mollsvc worker` process on the same deployment."""
    return subprocess.Popen(
        [sys.executable, "-m", "api.cli", "worker", "--threads", str(threads)],
        env=_env(settings),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def wait_for(predicate, timeout: float = 60.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_embedded_job_runs_once_and_redelivery_changes_nothing(settings: WorkerSettings):
    queue = JobQueue(settings)
    queue.start_embedded()
    try:
        record = queue.submit("probe", {"seconds": 0.3})
        assert record["state"] == "queued"
        done = queue.wait(record["id"], timeout=30)
    finally:
        queue.stop()
    assert done["state"] == "done", done
    assert done["result"] == {"slept_s": 0.3, "attempt": 1}
    assert done["attempts"] == 1 and done["progress"] == 1.0
    assert done["timings"]["running_s"] >= 0.3
    # the same message delivered again (a retry, a duplicate) finds the job final
    queue._task_job(record["id"])
    again = queue.get(record["id"])
    assert again["finished_at"] == done["finished_at"] and again["attempts"] == 1


def test_bad_parameters_and_kinds_are_refused_before_queueing(settings: WorkerSettings):
    queue = JobQueue(settings)
    with pytest.raises(InvalidParameters, match="seconds"):
        queue.submit("probe", {"seconds": -1})
    with pytest.raises(UnknownJobKind, match="probe"):
        queue.submit("no-such-kind", {})
    assert queue.store.list() == []


def test_transient_failure_is_retried_with_backoff(settings: WorkerSettings, monkeypatch):
    calls: list[float] = []

    def flaky(ctx, params, progress):
        calls.append(time.monotonic())
        if len(calls) < 3:
            raise OSError("disk hiccup")
        return {"attempt": ctx.attempt}

    monkeypatch.setitem(job_kinds.KINDS, "flaky", job_kinds.JobKind("flaky", run=flaky))
    queue = JobQueue(settings)
    queue.start_embedded()
    try:
        record = queue.submit("flaky", {})
        done = queue.wait(record["id"], timeout=60)
    finally:
        queue.stop()
    assert done["state"] == "done", done
    assert done["result"] == {"attempt": 3} and done["attempts"] == 3
    # delays of 1 s then 2 s (the scheduler checks once a second)
    gaps = np.diff(calls)
    assert gaps[0] >= 0.9 and gaps[1] >= 1.9 and gaps[1] > gaps[0]


def test_permanent_failure_fails_at_once(settings: WorkerSettings, monkeypatch):
    def bad(ctx, params, progress):
        raise InvalidParameters("nothing to do with these parameters")

    monkeypatch.setitem(job_kinds.KINDS, "bad", job_kinds.JobKind("bad", run=bad))
    queue = JobQueue(settings)
    queue.start_embedded()
    try:
        done = queue.wait(queue.submit("bad", {})["id"], timeout=30)
    finally:
        queue.stop()
    assert done["state"] == "failed" and done["attempts"] == 1
    assert done["error"] == "nothing to do with these parameters"


def test_job_of_a_killed_worker_is_rerun_and_completes_once(settings: WorkerSettings):
    queue = JobQueue(settings)  # submits only: no consumer in this process
    first = start_worker(settings)
    second = None
    try:
        record = queue.submit("probe", {"seconds": 3.0})
        wait_for(
            lambda: queue.get(record["id"])["progress"] > 0.05, what="the job to make progress"
        )
        first.send_signal(signal.SIGKILL)
        first.wait(10)
        assert queue.get(record["id"])["state"] == "running"  # nobody knows it died yet
        second = start_worker(settings)
        done = wait_for(
            lambda: (r := queue.get(record["id"]))["state"] in ("done", "failed") and r,
            timeout=90,
            what="the re-run to finish",
        )
    finally:
        for proc in (first, second):
            if proc is not None:
                stop(proc)
    assert done["state"] == "done", done
    assert done["attempts"] == 2 and done["result"] == {"slept_s": 3.0, "attempt": 2}


def test_jobs_queued_while_nothing_consumes_complete_after_a_restart(settings: WorkerSettings):
    from fastapi.testclient import TestClient

    from api.app import create_app
    from api.settings import Settings

    queued = JobQueue(settings)
    ids = [queued.submit("probe", {"seconds": 0.1})["id"] for _ in range(3)]
    assert {queued.get(i)["state"] for i in ids} == {"queued"}
    app = create_app(Settings(**settings.model_dump(), register_sample=False))
    with TestClient(app) as client:  # the API starts its embedded consumer
        for job_id in ids:
            wait_for(
                lambda j=job_id: client.get(f"/jobs/{j}").json()["state"] == "done",
                what=f"job {job_id}",
            )
        listed = client.get("/jobs", params={"kind": "probe"}).json()
    assert {r["id"] for r in listed} == set(ids)


@pytest.fixture
def sample_mission(settings: WorkerSettings) -> tuple[MissionService, str]:
    service = MissionService.open(settings.data_dir, settings.database_url, 64 << 20)
    scene = register_sample_scene(service.scenes)
    mission = service.create_mission(scene).id
    rng = np.random.default_rng(3)
    grid = service.scenes.open(scene).grid
    from mollsvc.service.missions import SampleBatch

    r, c = rng.integers(0, grid.height, 400), rng.integers(0, grid.width, 400)
    x, y = grid.rowcol_to_xy(r, c)
    cost = np.exp(rng.uniform(np.log(16), np.log(5000), 400))
    service.ingest(mission, SampleBatch("b0", x, y, cost, np.full(400, 3.0)))
    return service, mission


def test_feature_selection_refuses_to_derive_a_mission_from_an_experts_mission(settings):
    from mollsvc.errors import InvalidParameters
    from mollsvc.service.missions import Hyperparameters

    service = MissionService.open(settings.data_dir, settings.database_url, 64 << 20)
    scene = register_sample_scene(service.scenes)
    mission = service.create_mission(scene, Hyperparameters(learner="experts")).id
    queue = JobQueue(settings, service)
    with pytest.raises(InvalidParameters, match="seed learner"):
        queue.submit("feature-selection", {"mission": mission, "create_mission": True})
    assert queue.submit("feature-selection", {"mission": mission})["state"] == "queued"


def test_costmap_export_fans_out_over_two_workers(settings, sample_mission, tmp_path):
    service, mission = sample_mission
    queue = JobQueue(settings, service)
    workers = [start_worker(settings), start_worker(settings)]
    try:
        record = queue.submit("costmap-export", {"mission": mission, "band_rows": 512})
        done = queue.wait(record["id"], timeout=120)
    finally:
        for proc in workers:
            stop(proc)
    assert done["state"] == "done", done
    grid = service.scenes.open(service.mission(mission).scene).grid
    assert done["params"]["band_rows"] == 512 and grid.height > 512  # more than one chunk
    assert done["result"]["model_versions"] == [service.mission(mission).version]
    reference = write_prediction_tif(
        service, mission, Window(0, 0, grid.width, grid.height), tmp_path / "ref.tif"
    )
    with (
        rasterio.open(queue.file(record["id"], "costmap.tif")[0]) as got,
        rasterio.open(reference) as want,
    ):
        assert got.crs == want.crs and got.transform == want.transform
        assert got.descriptions == ("cost", "sigma", "confidence")
        np.testing.assert_array_equal(got.read(), want.read())
        assert got.overviews(1) == want.overviews(1)


def test_feature_selection_job_creates_a_mission_on_the_kept_features(settings, sample_mission):
    service, mission = sample_mission
    queue = JobQueue(settings, service)
    queue.start_embedded()
    try:
        record = queue.submit("feature-selection", {"mission": mission, "create_mission": True})
        done = queue.wait(record["id"], timeout=60)
    finally:
        queue.stop()
    assert done["state"] == "done", done
    _, kept = service.feature_selection(mission)
    assert done["result"]["kept"] == kept
    assert set(done["result"]["dropped"]) == set(
        service.feature_names(service.mission(mission))
    ) - set(kept)
    created = service.mission(done["result"]["created_mission"])
    assert service.feature_names(created) == kept and created.stats.k == len(kept)
