"""Precedence: deferrable work pauses while urgent work runs, and never longer than its
bound; with nothing urgent it does not pause at all."""

from __future__ import annotations

import threading
import time

import pytest

from mollsvc.precedence import Precedence


def test_with_nothing_urgent_a_pause_returns_at_once():
    precedence = Precedence(max_wait_s=1.0)
    t0 = time.perf_counter()
    precedence.pause_for_urgent()
    assert time.perf_counter() - t0 < 0.01


def test_deferrable_work_resumes_when_the_urgent_block_ends():
    precedence = Precedence(max_wait_s=5.0)
    entered, resumed = threading.Event(), []

    def urgent() -> None:
        with precedence.urgent():
            entered.set()
            time.sleep(0.2)
            resumed.append(("urgent done", time.perf_counter()))

    thread = threading.Thread(target=urgent)
    thread.start()
    entered.wait()
    precedence.pause_for_urgent()
    resumed.append(("deferred", time.perf_counter()))
    thread.join()
    assert [what for what, _ in resumed] == ["urgent done", "deferred"]
    assert resumed[1][1] - resumed[0][1] < 0.1


def test_a_pause_lasts_at_most_max_wait_s_however_long_the_urgent_work():
    precedence = Precedence(max_wait_s=0.05)
    with precedence.urgent():
        t0 = time.perf_counter()
        precedence.pause_for_urgent()
        waited = time.perf_counter() - t0
    assert 0.04 <= waited < 0.5


def test_overlapping_urgent_blocks_hold_the_pause_until_the_last_one_ends():
    precedence = Precedence(max_wait_s=5.0)
    first = precedence.urgent()
    first.__enter__()
    with precedence.urgent():
        pass
    released = threading.Timer(0.1, first.__exit__, (None, None, None))
    released.start()
    t0 = time.perf_counter()
    precedence.pause_for_urgent()
    assert time.perf_counter() - t0 >= 0.08
    released.join()


def test_a_negative_bound_is_refused():
    with pytest.raises(ValueError, match="max_wait_s"):
        Precedence(max_wait_s=-1)
