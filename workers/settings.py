"""Settings shared by the API server and worker processes (env vars MOLLSVC_<NAME>)."""

from __future__ import annotations

from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict


class WorkerSettings(BaseSettings):
    """Where state lives and how jobs are queued.

    data_dir: scenes, uploads, exports and (by default) the SQLite databases;
    database_url: missions and job records (default SQLite DATA_DIR/mollsvc.db);
    queue_url: None for Huey's SQLite queue DATA_DIR/queue.db, or redis://host:port/db;
    queue_name: the Huey queue's name (deployments sharing one Redis use different names);
    embedded_worker: the API runs a consumer in-process (turn off when separate
    `mollsvc worker` processes consume the queue); worker_threads: tasks run at once per
    consumer; job_lease_s: a running task with no heartbeat for this long (seconds) is
    taken to have lost its worker and is queued again; job_attempts: runs per task before
    the job fails; cache_mb: the decoded-block cache of this process (MiB).
    """

    model_config = SettingsConfigDict(env_prefix="MOLLSVC_", extra="ignore")

    data_dir: Path = Path("mollsvc-data")
    database_url: str | None = None
    queue_url: str | None = None
    queue_name: str = "mollsvc"
    embedded_worker: bool = True
    worker_threads: int = 1
    job_lease_s: float = 30.0
    job_attempts: int = 3
    cache_mb: int = 512
