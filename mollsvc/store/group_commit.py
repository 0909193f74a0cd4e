"""Group commit: writers that arrive while a transaction commits share the next one.

A database with one writer (SQLite) or a costly commit (an fsync each) caps how many
transactions per second a process can make. Here each caller hands over its work and
blocks; one of the waiting callers (the leader) runs the work of every caller queued so far
in one transaction, commits once, and wakes them. Each caller still returns only after its
own work has been committed, with its own result or error.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any


@dataclass(eq=False)
class Job:
    """One caller's work, its key (the group runs jobs sorted by key, stable within one),
    and its outcome once the group has committed."""

    key: str
    work: Callable[..., Any]
    result: Any = None
    error: BaseException | None = None
    done: bool = False


class GroupCommit:
    """Runs queued jobs in groups of at most `max_group` through `run_group(jobs)`, one group
    at a time. `run_group` sets each job's result or error (a job that failed must leave the
    others intact); if it raises, every job of the group without an error gets that one."""

    def __init__(self, run_group: Callable[[list[Job]], None], max_group: int = 64) -> None:
        if max_group < 1:
            raise ValueError(f"max_group must be >= 1, got {max_group}")
        self._run_group = run_group
        self.max_group = max_group
        self._cond = threading.Condition()
        self._queue: list[Job] = []
        self._busy = False

    def run(self, key: str, work: Callable[..., Any]) -> Any:
        """`work`'s result once its group has committed (or its error, raised)."""
        job = Job(key, work)
        with self._cond:
            self._queue.append(job)
        while True:
            with self._cond:
                while self._busy and not job.done:
                    self._cond.wait()
                if job.done:
                    break
                self._busy = True
                group = self._queue[: self.max_group]
                del self._queue[: self.max_group]
            try:
                self._run_group(sorted(group, key=lambda j: j.key))
            except BaseException as exc:
                for j in group:
                    if j.error is None:
                        j.error = exc
            finally:
                with self._cond:
                    for j in group:
                        j.done = True
                    self._busy = False
                    self._cond.notify_all()
        if job.error is not None:
            raise job.error
        return job.result

    @contextmanager
    def exclusive(self) -> Iterator[None]:
        """Hold off every group while the block runs (a transaction of its own)."""
        with self._cond:
            while self._busy:
                self._cond.wait()
            self._busy = True
        try:
            yield
        finally:
            with self._cond:
                self._busy = False
                self._cond.notify_all()
