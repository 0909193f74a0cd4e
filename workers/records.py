"""Job records in the mission database (SQLite in the data directory, or PostgreSQL).

A job is one row of `jobs` (state, progress 0–1 with a message, parameters, result or
error, timings, attempts); work that fans out has one row per chunk in `job_chunks`, each
holding its own state and result payload. Rows are the truth the queue is checked
against: a task that finds its job or chunk already done does nothing, so a message
delivered twice (a retry, a re-run after a worker died) changes nothing.

Liveness: while a task runs, its worker refreshes `heartbeat_at` (Unix seconds) every few
seconds; a running row whose heartbeat is older than the lease belongs to a dead worker
and is claimed back by `claim_stale` so its task can be queued again.
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass

from sqlalchemy import (
    Column,
    Float,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
    and_,
    func,
    insert,
    or_,
    select,
    update,
)
from sqlalchemy.engine import Engine

from mollsvc.store import engine_for

metadata = MetaData()

jobs = Table(
    "jobs",
    metadata,
    Column("id", String(32), primary_key=True),
    Column("kind", String(64), nullable=False),
    # queued → running → done | failed; `phase` says which task runs it next:
    # main (the job's own task), chunks (its chunk tasks), finish (combining them)
    Column("state", String(16), nullable=False),
    Column("phase", String(16), nullable=False, default="main"),
    Column("progress", Float, nullable=False, default=0.0),
    Column("message", Text, nullable=False, default=""),
    Column("params", Text, nullable=False),
    Column("result", Text),
    Column("error", Text),
    Column("attempts", Integer, nullable=False, default=0),
    Column("n_chunks", Integer, nullable=False, default=0),
    Column("submitted_at", Float, nullable=False),
    Column("started_at", Float),
    Column("finished_at", Float),
    Column("heartbeat_at", Float),
)

job_chunks = Table(
    "job_chunks",
    metadata,
    Column("job_id", String(32), primary_key=True),
    Column("idx", Integer, primary_key=True),
    Column("state", String(16), nullable=False),
    Column("params", Text, nullable=False),
    Column("payload", LargeBinary),
    Column("attempts", Integer, nullable=False, default=0),
    Column("started_at", Float),
    Column("finished_at", Float),
    Column("heartbeat_at", Float),
)

FINAL = ("done", "failed")


class JobNotFound(Exception):
    """No job with that id."""


@dataclass(frozen=True)
class StaleTask:
    """A running job phase or chunk whose worker stopped sending heartbeats."""

    job_id: str
    phase: str
    idx: int | None
    attempts: int


def _public(row) -> dict:
    """A job row as shown by the API and the CLI."""
    d = dict(row._mapping)
    d["params"] = json.loads(d["params"])
    d["result"] = None if d["result"] is None else json.loads(d["result"])
    timings = {}
    if d["started_at"] is not None:
        timings["queued_s"] = round(d["started_at"] - d["submitted_at"], 3)
        end = d["finished_at"] or time.time()
        timings["running_s"] = round(end - d["started_at"], 3)
    d["timings"] = timings
    return d


class JobStore:
    """Job and chunk rows in the database at `url` (an SQLAlchemy URL)."""

    def __init__(self, url: str, engine: Engine | None = None) -> None:
        self.url = url
        self.engine = engine or engine_for(url)
        metadata.create_all(self.engine)

    def _write(self):
        return self.engine.execution_options(write_lock=True).begin()

    # --- jobs -----------------------------------------------------------------------------

    def create(self, kind: str, params: dict) -> dict:
        job_id = f"j{uuid.uuid4().hex[:12]}"
        with self._write() as conn:
            conn.execute(
                insert(jobs).values(
                    id=job_id,
                    kind=kind,
                    state="queued",
                    phase="main",
                    progress=0.0,
                    message="queued",
                    params=json.dumps(params),
                    attempts=0,
                    n_chunks=0,
                    submitted_at=time.time(),
                )
            )
        return self.get(job_id)

    def row(self, job_id: str):
        with self.engine.connect() as conn:
            row = conn.execute(select(jobs).where(jobs.c.id == job_id)).first()
        if row is None:
            raise JobNotFound(f"no job {job_id!r}")
        return row

    def get(self, job_id: str) -> dict:
        """The job as shown to users (params and result decoded, timings in seconds)."""
        return _public(self.row(job_id))

    def list(self, limit: int = 50, kind: str | None = None) -> list[dict]:
        """The most recent jobs first."""
        query = select(jobs).order_by(jobs.c.submitted_at.desc()).limit(limit)
        if kind is not None:
            query = query.where(jobs.c.kind == kind)
        with self.engine.connect() as conn:
            return [_public(r) for r in conn.execute(query).all()]

    def start(self, job_id: str, phase: str) -> bool:
        """Mark the job running in `phase` (one more attempt); False if it is already
        final or in another phase (the message is stale: do nothing)."""
        now = time.time()
        with self._write() as conn:
            res = conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.phase == phase, jobs.c.state.notin_(FINAL))
                .values(
                    state="running",
                    attempts=jobs.c.attempts + 1,
                    heartbeat_at=now,
                    started_at=func.coalesce(jobs.c.started_at, now),
                )
            )
        return res.rowcount == 1

    def progress(self, job_id: str, fraction: float, message: str) -> None:
        with self._write() as conn:
            conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(
                    progress=round(min(max(float(fraction), 0.0), 1.0), 4),
                    message=message,
                    heartbeat_at=time.time(),
                )
            )

    def heartbeat(self, job_id: str, idx: int | None = None) -> None:
        table, where = (jobs, jobs.c.id == job_id) if idx is None else self._chunk(job_id, idx)
        with self._write() as conn:
            conn.execute(
                update(table)
                .where(where, table.c.state == "running")
                .values(heartbeat_at=time.time())
            )

    def finish(self, job_id: str, result: object) -> bool:
        """Record the result; False if the job was already final (nothing changes)."""
        with self._write() as conn:
            res = conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(
                    state="done",
                    progress=1.0,
                    message="done",
                    result=json.dumps(result),
                    finished_at=time.time(),
                )
            )
        return res.rowcount == 1

    def fail(self, job_id: str, error: str) -> None:
        with self._write() as conn:
            conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(state="failed", error=error, message="failed", finished_at=time.time())
            )

    def requeue(self, job_id: str, message: str, idx: int | None = None) -> None:
        """Back to queued (a retry is scheduled) with a message saying why."""
        if idx is not None:
            with self._write() as conn:
                conn.execute(
                    update(job_chunks).where(*self._chunk(job_id, idx)[1:]).values(state="queued")
                )
        with self._write() as conn:
            conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(state="queued" if idx is None else "running", message=message)
            )

    # --- chunks ---------------------------------------------------------------------------

    @staticmethod
    def _chunk(job_id: str, idx: int):
        return job_chunks, and_(job_chunks.c.job_id == job_id, job_chunks.c.idx == idx)

    def add_chunks(self, job_id: str, chunk_params: list[dict]) -> list[int]:
        """Create the job's chunks (once: a re-run of the planning task keeps the rows it
        made before) and move it to the chunks phase; returns the indices not yet done."""
        with self._write() as conn:
            have = conn.execute(
                select(func.count()).select_from(job_chunks).where(job_chunks.c.job_id == job_id)
            ).scalar_one()
            if not have and chunk_params:
                conn.execute(
                    insert(job_chunks),
                    [
                        {"job_id": job_id, "idx": i, "state": "queued", "params": json.dumps(p)}
                        for i, p in enumerate(chunk_params)
                    ],
                )
            conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(phase="chunks", n_chunks=len(chunk_params), heartbeat_at=time.time())
            )
            pending = conn.execute(
                select(job_chunks.c.idx).where(
                    job_chunks.c.job_id == job_id, job_chunks.c.state != "done"
                )
            ).all()
        return sorted(r[0] for r in pending)

    def start_chunk(self, job_id: str, idx: int) -> tuple[dict, int] | None:
        """Mark a chunk running and return its parameters and run count; None if it is
        already done or its job is final (the message is stale)."""
        now = time.time()
        _, where = self._chunk(job_id, idx)
        with self._write() as conn:
            state = conn.execute(select(jobs.c.state).where(jobs.c.id == job_id)).scalar()
            if state is None or state in FINAL:
                return None
            res = conn.execute(
                update(job_chunks)
                .where(where, job_chunks.c.state != "done")
                .values(
                    state="running",
                    attempts=job_chunks.c.attempts + 1,
                    heartbeat_at=now,
                    started_at=func.coalesce(job_chunks.c.started_at, now),
                )
            )
            if res.rowcount != 1:
                return None
            params, attempts = conn.execute(
                select(job_chunks.c.params, job_chunks.c.attempts).where(where)
            ).one()
            conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(state="running", started_at=func.coalesce(jobs.c.started_at, now))
            )
        return json.loads(params), attempts

    def finish_chunk(self, job_id: str, idx: int, payload: bytes) -> tuple[int, int]:
        """Store a chunk's result (the first result stored wins); returns (done, total)."""
        _, where = self._chunk(job_id, idx)
        with self._write() as conn:
            conn.execute(
                update(job_chunks)
                .where(where, job_chunks.c.state != "done")
                .values(state="done", payload=payload, finished_at=time.time())
            )
            done, total = conn.execute(
                select(
                    func.count().filter(job_chunks.c.state == "done"),
                    func.count(),
                ).where(job_chunks.c.job_id == job_id)
            ).one()
            conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.state.notin_(FINAL))
                .values(
                    progress=round(0.95 * done / max(total, 1), 4),
                    message=f"{done} of {total} chunks done",
                    heartbeat_at=time.time(),
                )
            )
        return done, total

    def claim_finish(self, job_id: str) -> bool:
        """True exactly once, for the caller that sees every chunk done first: it then
        queues the finishing task."""
        pending = (
            select(func.count())
            .select_from(job_chunks)
            .where(job_chunks.c.job_id == job_id, job_chunks.c.state != "done")
            .scalar_subquery()
        )
        with self._write() as conn:
            res = conn.execute(
                update(jobs)
                .where(jobs.c.id == job_id, jobs.c.phase == "chunks", pending == 0)
                .values(phase="finish", heartbeat_at=time.time())
            )
        return res.rowcount == 1

    def chunk_payloads(self, job_id: str) -> list[bytes]:
        """Every chunk's result, by index."""
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(job_chunks.c.payload)
                .where(job_chunks.c.job_id == job_id)
                .order_by(job_chunks.c.idx)
            ).all()
        return [r[0] for r in rows]

    # --- dead workers ---------------------------------------------------------------------

    def claim_stale(self, lease_s: float) -> list[StaleTask]:
        """Running job phases and chunks with no heartbeat for `lease_s` seconds: each is
        claimed (its heartbeat refreshed, so only one caller gets it) and returned so the
        caller queues its task again."""
        now = time.time()
        cutoff = now - lease_s
        out: list[StaleTask] = []
        with self._write() as conn:
            # a job in its chunks phase has no task of its own running: its chunks do
            stale_jobs = conn.execute(
                select(jobs.c.id, jobs.c.phase, jobs.c.attempts).where(
                    jobs.c.state == "running",
                    jobs.c.phase != "chunks",
                    or_(jobs.c.heartbeat_at.is_(None), jobs.c.heartbeat_at < cutoff),
                )
            ).all()
            for job_id, phase, attempts in stale_jobs:
                conn.execute(
                    update(jobs)
                    .where(jobs.c.id == job_id)
                    .values(
                        state="queued", heartbeat_at=now, message="re-queued: its worker stopped"
                    )
                )
                out.append(StaleTask(job_id, phase, None, attempts))
            stale_chunks = conn.execute(
                select(job_chunks.c.job_id, job_chunks.c.idx, job_chunks.c.attempts).where(
                    job_chunks.c.state == "running",
                    or_(job_chunks.c.heartbeat_at.is_(None), job_chunks.c.heartbeat_at < cutoff),
                )
            ).all()
            for job_id, idx, attempts in stale_chunks:
                conn.execute(
                    update(job_chunks)
                    .where(*self._chunk(job_id, idx)[1:])
                    .values(state="queued", heartbeat_at=now)
                )
                out.append(StaleTask(job_id, "chunks", idx, attempts))
        return out
