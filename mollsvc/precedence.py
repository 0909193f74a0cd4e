"""Precedence of latency-bound work over work that can wait, among the threads of a process.

The threads share one interpreter lock (GIL). A prior patch computed while sample batches
are parsed and applied on other threads gives the lock up at every large numpy call and then
waits for it behind them (up to the switch interval, 5 ms, each time): a patch that takes
8 ms alone took 40 ms at the median and 200–300 ms at p99 under the full vehicle load. Work
that can wait calls `pause_for_urgent` between its steps and, while an `urgent` block runs,
sleeps there (without the lock) for at most `max_wait_s`, so it is delayed, never starved.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

MAX_WAIT_S = 0.05


class Precedence:
    """Urgent blocks (any number at once) and the pauses of deferrable work around them."""

    def __init__(self, max_wait_s: float = MAX_WAIT_S) -> None:
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s must be >= 0 s, got {max_wait_s}")
        self.max_wait_s = max_wait_s
        self._cond = threading.Condition()
        self._urgent = 0

    @contextmanager
    def urgent(self) -> Iterator[None]:
        """Deferrable work pauses while the block runs."""
        with self._cond:
            self._urgent += 1
        try:
            yield
        finally:
            with self._cond:
                self._urgent -= 1
                if self._urgent == 0:
                    self._cond.notify_all()

    def pause_for_urgent(self) -> None:
        """Return once no urgent block runs, or after max_wait_s (seconds) at most."""
        if self._urgent == 0:  # read without the lock: the common case costs nothing
            return
        with self._cond:
            self._cond.wait_for(lambda: self._urgent == 0, self.max_wait_s)
