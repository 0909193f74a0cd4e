"""A thread-safe LRU cache of decoded raster blocks, bounded in bytes ("paging").

Only the blocks in use stay in memory. Keys are opaque hashables chosen by the reader
(file, block row, block col); values are numpy (masked) arrays whose `nbytes` (data plus
mask) count against the budget. Concurrent misses of the same key decode once.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass

import numpy as np

DEFAULT_CACHE_BYTES = 512 * 1024 * 1024


@dataclass(frozen=True)
class CacheStats:
    """Counters since the cache was made; `bytes` is what it holds now."""

    hits: int
    misses: int
    evictions: int
    bytes: int
    max_bytes: int
    entries: int

    @property
    def hit_rate(self) -> float:
        total = self.hits + self.misses
        return self.hits / total if total else 0.0


def array_nbytes(value: np.ndarray) -> int:
    """Bytes held by an array, counting a masked array's mask; an axis broadcast (stride 0,
    e.g. one mask band shared by all) counts once."""
    nbytes = _held_bytes(np.ma.getdata(value))
    if isinstance(value, np.ma.MaskedArray) and value.mask is not np.ma.nomask:
        nbytes += _held_bytes(np.ma.getmaskarray(value))
    return nbytes


def _held_bytes(array: np.ndarray) -> int:
    held = (n for n, step in zip(array.shape, array.strides, strict=True) if step)
    return math.prod(held) * array.itemsize


def _freeze(value: np.ndarray) -> None:
    """Make a shared value read-only (a masked array's data and mask both)."""
    value.flags.writeable = False
    mask = np.ma.getmask(value)
    if mask is not np.ma.nomask:
        mask.flags.writeable = False


class BlockCache:
    """LRU of decoded blocks holding at most `max_bytes` (a larger block is returned, not kept)."""

    def __init__(self, max_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        if max_bytes < 0:
            raise ValueError(f"cache budget must be >= 0 bytes, got {max_bytes}")
        self.max_bytes = max_bytes
        self._lock = threading.Lock()
        self._entries: OrderedDict[Hashable, tuple[np.ndarray, int]] = OrderedDict()
        self._loading: dict[Hashable, threading.Event] = {}
        self._bytes = 0
        self._hits = self._misses = self._evictions = 0

    def get(self, key: Hashable, load: Callable[[], np.ndarray]) -> np.ndarray:
        """The cached value for `key`, or `load()`'s result (cached when it fits the budget).

        Returned arrays are shared: callers must not modify them.
        """
        while True:
            with self._lock:
                entry = self._entries.get(key)
                if entry is not None:
                    self._entries.move_to_end(key)
                    self._hits += 1
                    return entry[0]
                pending = self._loading.get(key)
                if pending is None:
                    self._misses += 1
                    event = self._loading[key] = threading.Event()
                    break
            pending.wait()
        try:
            value = load()
            _freeze(value)
            self._insert(key, value)
            return value
        finally:
            with self._lock:
                del self._loading[key]
            event.set()

    def peek(self, key: Hashable) -> np.ndarray | None:
        """The cached value for `key` (counted as a hit), or None without loading anything."""
        with self._lock:
            entry = self._entries.get(key)
            if entry is None:
                return None
            self._entries.move_to_end(key)
            self._hits += 1
            return entry[0]

    def _insert(self, key: Hashable, value: np.ndarray) -> None:
        size = array_nbytes(value)
        if size > self.max_bytes:
            return
        with self._lock:
            while self._bytes + size > self.max_bytes and self._entries:
                _, (_, old_size) = self._entries.popitem(last=False)
                self._bytes -= old_size
                self._evictions += 1
            self._entries[key] = (value, size)
            self._bytes += size

    def clear(self) -> None:
        """Drop every entry (counters are kept)."""
        with self._lock:
            self._entries.clear()
            self._bytes = 0

    def stats(self) -> CacheStats:
        with self._lock:
            return CacheStats(
                self._hits,
                self._misses,
                self._evictions,
                self._bytes,
                self.max_bytes,
                len(self._entries),
            )
