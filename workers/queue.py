"""The durable job queue: Huey on SQLite (embedded) or Redis (separate worker processes).

Three Huey tasks carry every job: `run_job` (the job's own work: the whole job, or its
plan of chunks), `run_chunk` (one chunk of a fanned-out job) and `finish_job` (combining
the chunks once all are done; queued exactly once by whichever chunk completes last).
The records in `workers.records` are the truth: every task checks them first, so a
message run twice does nothing the second time, and a task whose worker died (no
heartbeat for `job_lease_s`) is claimed back by any consumer's reaper and queued again.

Failures: bad input (a domain error) fails the job at once with its message; anything
else is retried with exponential backoff (1, 2, 4 … s) up to `job_attempts` runs.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path

from huey import RedisHuey, SqliteHuey
from huey.consumer import Consumer
from huey.exceptions import RetryTask

from mollsvc.errors import MollsvcError, TilesError
from mollsvc.service.missions import MissionService
from workers.jobs import KINDS, JobContext, JobKind
from workers.records import JobNotFound, JobStore, StaleTask
from workers.settings import WorkerSettings

log = logging.getLogger(__name__)

Progress = Callable[[float, str], None]
# errors that another run cannot fix: the job fails at once with the message
PERMANENT = (MollsvcError, TilesError, ValueError)


class UnknownJobKind(MollsvcError):
    """A job kind that is not registered."""


def build_huey(settings: WorkerSettings):
    """Huey on Redis when `queue_url` is set, else on SQLite DATA_DIR/queue.db."""
    name = settings.queue_name
    if settings.queue_url:
        return RedisHuey(name, url=settings.queue_url, results=False, blocking=True)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    return SqliteHuey(name, filename=str(Path(settings.data_dir) / "queue.db"), results=False)


class _EmbeddedConsumer(Consumer):
    """A consumer started from a non-main thread: the host process owns the signals."""

    def _set_signal_handlers(self) -> None:
        pass


class JobQueue:
    """Submit jobs, run their tasks, watch for dead workers."""

    def __init__(
        self,
        settings: WorkerSettings,
        service: MissionService | None = None,
    ) -> None:
        self.settings = settings
        self.service = service or MissionService.open(
            settings.data_dir, settings.database_url, settings.cache_mb * 1024 * 1024
        )
        self.store = JobStore(self.service.missions.url, self.service.missions.engine)
        self.files_root = Path(settings.data_dir) / "jobs"
        self.huey = build_huey(settings)
        self._run_job = self.huey.task(name="run_job")(self._task_job)
        self._run_chunk = self.huey.task(name="run_chunk")(self._task_chunk)
        self._finish_job = self.huey.task(name="finish_job")(self._task_finish)
        self._consumer: Consumer | None = None
        self._stop = threading.Event()
        self._reaper: threading.Thread | None = None

    # --- submitting -------------------------------------------------------------------------

    def submit(self, kind: str, params: dict) -> dict:
        """Check the parameters (a domain error → nothing queued), record and queue the job."""
        handler = self.kind(kind)
        if handler.validate is not None:
            params = handler.validate(self._context(None), params)
        record = self.store.create(kind, params)
        self._run_job(record["id"])
        return record

    def kind(self, kind: str) -> JobKind:
        try:
            return KINDS[kind]
        except KeyError:
            raise UnknownJobKind(
                f"unknown job kind {kind!r}; known: {', '.join(sorted(KINDS))}"
            ) from None

    def get(self, job_id: str) -> dict:
        return self.store.get(job_id)

    def file(self, job_id: str, name: str) -> tuple[Path, str]:
        """A file a done job wrote (named in its result's `files`) and its media type."""
        record = self.store.get(job_id)
        files = (record["result"] or {}).get("files", {}) if record["state"] == "done" else {}
        if name not in files:
            raise JobNotFound(
                f"job {job_id} has no file {name!r}; it has: {', '.join(files) or 'none'}"
            )
        return self.files_root / job_id / name, files[name]

    def wait(self, job_id: str, timeout: float | None = None, poll: float = 0.2) -> dict:
        """Block until the job is done or failed (or `timeout` seconds); its record."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            record = self.store.get(job_id)
            if record["state"] in ("done", "failed"):
                return record
            if deadline is not None and time.monotonic() > deadline:
                return record
            time.sleep(poll)

    # --- tasks ------------------------------------------------------------------------------

    def _context(self, job_id: str | None, attempt: int = 1) -> JobContext:
        folder = None if job_id is None else self.files_root / job_id
        return JobContext(self.service, job_id, folder, attempt)

    def _progress(self, job_id: str) -> Progress:
        last = [0.0]

        def report(fraction: float, message: str) -> None:
            now = time.monotonic()
            if now - last[0] >= 0.25 or fraction >= 1.0:
                last[0] = now
                self.store.progress(job_id, fraction, message)

        return report

    @contextlib.contextmanager
    def _heartbeat(self, job_id: str, idx: int | None = None) -> Iterator[None]:
        """Refresh the running row's heartbeat while the body runs."""
        done = threading.Event()
        period = max(self.settings.job_lease_s / 4.0, 0.2)

        def beat() -> None:
            while not done.wait(period):
                try:
                    self.store.heartbeat(job_id, idx)
                except Exception:  # a missed beat is retried next period
                    log.exception("heartbeat of job %s failed", job_id)

        thread = threading.Thread(target=beat, name=f"heartbeat-{job_id}", daemon=True)
        thread.start()
        try:
            yield
        finally:
            done.set()
            thread.join()

    def _guard(self, job_id: str, attempts: int, idx: int | None, body: Callable[[], None]) -> None:
        """Run a task body: permanent errors fail the job, others retry with backoff."""
        try:
            with self._heartbeat(job_id, idx):
                body()
        except PERMANENT as exc:
            log.warning("job %s failed: %s", job_id, exc)
            self.store.fail(job_id, str(exc))
        except Exception as exc:
            detail = f"{type(exc).__name__}: {exc}"
            if attempts >= self.settings.job_attempts:
                log.error("job %s failed after %d runs: %s", job_id, attempts, detail)
                self.store.fail(job_id, f"failed after {attempts} runs: {detail}")
                return
            delay = 2.0 ** (attempts - 1)
            log.warning("job %s: %s; retrying in %.0f s", job_id, detail, delay)
            log.debug("%s", traceback.format_exc())
            self.store.requeue(job_id, f"retrying in {delay:.0f} s after: {detail}", idx)
            raise RetryTask(detail, delay=delay) from exc

    def _load(self, job_id: str, attempts: int | None = None):
        """(handler, params, context, run count) of a job about to run a task."""
        row = self.store.row(job_id)
        runs = row.attempts if attempts is None else attempts
        params = self.store.get(job_id)["params"]
        return self.kind(row.kind), params, self._context(job_id, runs), runs

    def _task_job(self, job_id: str) -> None:
        if not self.store.start(job_id, "main"):
            return
        handler, params, ctx, runs = self._load(job_id)

        def body() -> None:
            progress = self._progress(job_id)
            if handler.plan is None:
                self.store.finish(job_id, handler.run(ctx, params, progress))
                return
            pending = self.store.add_chunks(job_id, handler.plan(ctx, params, progress))
            for idx in pending:
                self._run_chunk(job_id, idx)
            if not pending and self.store.claim_finish(job_id):
                self._finish_job(job_id)

        self._guard(job_id, runs, None, body)

    def _task_chunk(self, job_id: str, idx: int) -> None:
        started = self.store.start_chunk(job_id, idx)
        if started is None:
            if self.store.claim_finish(job_id):  # a crash may have left the finish unqueued
                self._finish_job(job_id)
            return
        chunk, attempts = started
        handler, params, ctx, _ = self._load(job_id, attempts)

        def body() -> None:
            payload = handler.chunk(ctx, params, chunk, lambda f, m: None)
            done, total = self.store.finish_chunk(job_id, idx, payload)
            if done == total and self.store.claim_finish(job_id):
                self._finish_job(job_id)

        self._guard(job_id, attempts, idx, body)

    def _task_finish(self, job_id: str) -> None:
        if not self.store.start(job_id, "finish"):
            return
        handler, params, ctx, runs = self._load(job_id)

        def body() -> None:
            payloads = self.store.chunk_payloads(job_id)
            self.store.finish(job_id, handler.finish(ctx, params, payloads, self._progress(job_id)))

        self._guard(job_id, runs, None, body)

    # --- dead workers -------------------------------------------------------------------------

    def reap(self) -> list[StaleTask]:
        """Queue again every task whose worker stopped sending heartbeats."""
        stale = self.store.claim_stale(self.settings.job_lease_s)
        for task in stale:
            if task.attempts >= self.settings.job_attempts:
                self.store.fail(task.job_id, f"its worker died {task.attempts} times")
            elif task.idx is not None:
                self._run_chunk(task.job_id, task.idx)
            elif task.phase == "finish":
                self._finish_job(task.job_id)
            else:
                self._run_job(task.job_id)
            log.warning("job %s: worker lost; re-queued %s", task.job_id, task)
        return stale

    def _reap_forever(self) -> None:
        period = min(max(self.settings.job_lease_s / 3.0, 0.2), 5.0)
        while not self._stop.wait(period):
            try:
                self.reap()
            except Exception:
                log.exception("reaping stale jobs failed")

    # --- consumers ----------------------------------------------------------------------------

    def _make_consumer(self, cls: type[Consumer], threads: int) -> Consumer:
        return cls(
            self.huey,
            workers=threads,
            worker_type="thread",
            periodic=False,
            initial_delay=0.05,
            backoff=1.5,
            max_delay=0.5,
        )

    def start_embedded(self) -> None:
        """Run a consumer (and the reaper) in background threads of this process."""
        if self._consumer is not None:
            return
        self._consumer = self._make_consumer(_EmbeddedConsumer, self.settings.worker_threads)
        self._consumer.start()
        self._start_reaper()

    def _start_reaper(self) -> None:
        self._stop.clear()
        self._reaper = threading.Thread(target=self._reap_forever, name="reaper", daemon=True)
        self._reaper.start()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the embedded consumer, letting running tasks finish for up to `timeout` s
        (an unfinished one is re-run by the next consumer once its lease expires)."""
        self._stop.set()
        if self._consumer is not None:
            self._consumer.shutdown_timeout = timeout
            self._consumer.stop(graceful=True)
            self._consumer = None

    def run_worker(self, threads: int | None = None) -> None:
        """Consume in this process until SIGINT/SIGTERM (the `mollsvc worker` command)."""
        consumer = self._make_consumer(Consumer, threads or self.settings.worker_threads)
        self._start_reaper()
        try:
            consumer.run()
        finally:
            self._stop.set()

    def healthcheck(self) -> None:
        """Raise unless the queue and the database answer."""
        self.huey.pending_count()
        self.store.list(limit=1)


__all__ = ["JobQueue", "UnknownJobKind", "build_huey"]
