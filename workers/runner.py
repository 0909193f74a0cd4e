"""An in-process job runner: one background thread, job records persisted as JSON files.

Jobs report progress (0–1 and a message); a record survives the process (a job that was
running when the process died is marked failed on restart, never silently lost).
"""

from __future__ import annotations

import json
import logging
import threading
import time
import traceback
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from tiles.store import write_json_atomic

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]


class JobNotFound(Exception):
    """No job with that id."""


class JobRunner:
    """Runs `fn(progress, *args)` in the background and records state in DATA_DIR/jobs."""

    def __init__(self, data_dir: str | Path, workers: int = 1) -> None:
        self.root = Path(data_dir) / "jobs"
        self.root.mkdir(parents=True, exist_ok=True)
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="job")
        self._lock = threading.Lock()
        for path in self.root.glob("*.json"):
            record = json.loads(path.read_text())
            if record["state"] in ("queued", "running"):
                record.update(state="failed", error="the server stopped while the job ran")
                write_json_atomic(path, record)

    def _save(self, record: dict) -> None:
        with self._lock:
            write_json_atomic(self.root / f"{record['id']}.json", record)

    def submit(self, kind: str, fn: Callable[..., object], *args: object) -> dict:
        record = {
            "id": f"j{uuid.uuid4().hex[:12]}",
            "kind": kind,
            "state": "queued",
            "progress": 0.0,
            "message": "queued",
            "result": None,
            "error": None,
            "submitted_at": time.time(),
            "started_at": None,
            "finished_at": None,
        }
        self._save(record)
        self._pool.submit(self._run, record, fn, args)
        return record

    def _run(self, record: dict, fn: Callable[..., object], args: tuple) -> None:
        record.update(state="running", started_at=time.time(), message="started")
        self._save(record)
        last = [0.0]

        def progress(fraction: float, message: str) -> None:
            now = time.monotonic()
            if now - last[0] > 0.25 or fraction >= 1.0:
                last[0] = now
                record.update(progress=round(float(fraction), 4), message=message)
                self._save(record)

        try:
            result = fn(progress, *args)
            record.update(state="done", progress=1.0, message="done", result=result)
        except Exception as exc:
            log.warning("job %s failed: %s", record["id"], exc)
            record.update(state="failed", error=str(exc) or traceback.format_exc(limit=1))
        record["finished_at"] = time.time()
        self._save(record)

    def get(self, job_id: str) -> dict:
        path = self.root / f"{job_id}.json"
        if not job_id.isalnum() or not path.is_file():
            raise JobNotFound(f"no job {job_id!r}")
        return json.loads(path.read_text())

    def shutdown(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)
