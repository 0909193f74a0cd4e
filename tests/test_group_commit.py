"""Group commit: callers that arrive while a group commits share the next one, each gets its
own result or error, and nobody returns before the group that holds its work has finished."""

from __future__ import annotations

import threading
import time

import pytest

from mollsvc.store.group_commit import GroupCommit, Job


class Recorder:
    """A `run_group` that runs each job's work, records the groups, and can fail commits."""

    def __init__(self, commit_s: float = 0.05) -> None:
        self.groups: list[list[str]] = []
        self.commit_s = commit_s
        self.fail_commit = False
        self.committed: set[str] = set()

    def __call__(self, jobs: list[Job]) -> None:
        self.groups.append([j.key for j in jobs])
        for job in jobs:
            try:
                job.result = job.work()
            except Exception as exc:
                job.error = exc
        time.sleep(self.commit_s)  # the commit
        if self.fail_commit:
            raise OSError("disk full")
        self.committed.update(j.key for j in jobs if j.error is None)


def run_all(group: GroupCommit, recorder: Recorder, works: dict[str, object]) -> dict:
    """Start one thread per work at once; {key: result or exception}, each checked to have
    returned only after its own group committed."""
    out: dict = {}
    start = threading.Barrier(len(works))

    def call(key: str, work) -> None:
        start.wait()
        try:
            out[key] = group.run(key, work)
            assert key in recorder.committed, "returned before its work was committed"
        except Exception as exc:
            out[key] = exc

    threads = [threading.Thread(target=call, args=kw) for kw in works.items()]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def test_callers_waiting_during_a_commit_share_the_next_one_and_get_their_own_results():
    recorder = Recorder()
    group = GroupCommit(recorder, max_group=64)
    out = run_all(group, recorder, {f"k{i:02d}": (lambda i=i: i * i) for i in range(12)})
    assert out == {f"k{i:02d}": i * i for i in range(12)}
    assert sorted(k for g in recorder.groups for k in g) == sorted(out)
    assert len(recorder.groups) < 12, "some callers must have shared a commit"
    assert all(g == sorted(g) for g in recorder.groups), "a group runs in key order"


def test_a_failing_work_fails_alone_and_a_failed_commit_fails_every_caller_in_it():
    recorder = Recorder()
    group = GroupCommit(recorder)

    def bad() -> None:
        raise ValueError("bad batch")

    out = run_all(group, recorder, {"a": lambda: 1, "b": bad, "c": lambda: 3})
    assert out["a"] == 1 and out["c"] == 3 and isinstance(out["b"], ValueError)

    recorder.fail_commit = True
    out = run_all(group, recorder, {"d": lambda: 4, "e": lambda: 5})
    assert all(isinstance(v, OSError) for v in out.values())
    assert not {"d", "e"} & recorder.committed


def test_groups_hold_at_most_max_group_jobs_and_exclusive_blocks_keep_groups_out():
    recorder = Recorder(commit_s=0.02)
    group = GroupCommit(recorder, max_group=3)
    out = run_all(group, recorder, {f"k{i}": (lambda i=i: i) for i in range(10)})
    assert len(out) == 10 and max(len(g) for g in recorder.groups) <= 3

    inside = threading.Event()
    with group.exclusive():
        t = threading.Thread(target=lambda: (group.run("late", lambda: None), inside.set()))
        t.start()
        assert not inside.wait(0.2), "a group ran during an exclusive block"
    t.join(5)
    assert inside.is_set()
    with pytest.raises(ValueError):
        GroupCommit(recorder, max_group=0)
