"""Process memory tuning for block-by-block array work.

Block pipelines allocate and free many arrays of a few MiB. glibc serves those with fresh
mmap'd pages (and trims freed heap back to the OS), so every temporary pays its page faults
again: measured 50 → 42 ms per 512-px feature block. Raising the mmap and trim thresholds
keeps freed blocks in the heap for the next one; peak memory is unchanged (what was freed is
reused, not grown), only its return to the OS is deferred.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_BYTES = 32 << 20
TRIM_THRESHOLD_BYTES = 128 << 20


@functools.cache
def retain_freed_memory() -> bool:
    """Set glibc's malloc thresholds once per process; False where libc is not glibc."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    libc = ctypes.CDLL(name)
    if not hasattr(libc, "mallopt") or not hasattr(libc, "gnu_get_libc_version"):
        return False
    return bool(
        libc.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
        and libc.mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES)
    )
