"""The reversible-learning ledger policy (pure arrays; no I/O).

Each scene cell holds at most one training example: the mean ln cost of the perception
estimates for that cell at the best (closest) range seen. Ranges are compared in buckets of
`range_bucket_m` metres (bucket = floor(range / range_bucket_m)), which makes the outcome
independent of the order estimates arrive in:
- an estimate in a closer bucket than the cell's replaces its example (unlearn old, learn new);
- one in the same bucket is averaged into the example (correlated, not independent);
- one in a farther bucket is ignored; so is any estimate beyond `max_range_m`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LedgerPolicy:
    """max_range_m: estimates farther from the vehicle are ignored (m).
    range_bucket_m: ranges within one bucket of this width count as the same range (m)."""

    max_range_m: float = 12.0
    range_bucket_m: float = 0.5

    def __post_init__(self) -> None:
        if not (self.max_range_m > 0 and self.range_bucket_m > 0):
            raise ValueError("max_range_m and range_bucket_m must be > 0 m")

    def bucket(self, range_m: np.ndarray) -> np.ndarray:
        """Range bucket (int64) of ranges in metres."""
        return np.floor(np.asarray(range_m, np.float64) / self.range_bucket_m).astype(np.int64)


@dataclass
class CellExamples:
    """Ledger rows: cell ids (m,) int64, bucket (m,) int64, sum_y (m,) float64 (Σ ln cost of
    the estimates in that bucket), count (m,) int64. The example is sum_y / count."""

    cells: np.ndarray
    bucket: np.ndarray
    sum_y: np.ndarray
    count: np.ndarray

    @classmethod
    def empty(cls) -> CellExamples:
        return cls(np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0), np.empty(0, np.int64))

    @property
    def y(self) -> np.ndarray:
        """The examples: mean ln cost per cell (m,)."""
        return self.sum_y / self.count

    def __len__(self) -> int:
        return len(self.cells)


@dataclass
class LedgerUpdate:
    """What a batch changes: rows to write, examples to unlearn and to learn, and counts.

    `unlearn` holds the previous rows of cells whose example changes; `learn` the new rows
    (their `y` is the new example); `learn` is also the set of rows to write.
    """

    unlearn: CellExamples
    learn: CellExamples
    new_cells: int
    replaced: int
    averaged: int
    ignored_farther: int


def merge(
    existing: CellExamples, cells: np.ndarray, bucket: np.ndarray, y: np.ndarray
) -> LedgerUpdate:
    """Merge estimates (cells (m,), bucket (m,), y (m,) ln cost) into the existing rows of the
    cells they touch (`existing` may also hold rows of other cells: they are left alone).

    Counts: new_cells — cells with no example before; replaced — cells whose example was
    replaced by a closer estimate; averaged — estimates averaged into an existing example of
    the same bucket; ignored_farther — estimates farther than their cell's best bucket.
    """
    cells = np.asarray(cells, np.int64)
    bucket = np.asarray(bucket, np.int64)
    y = np.asarray(y, np.float64)
    uniq, inverse = np.unique(cells, return_inverse=True)
    n = len(uniq)
    never = np.iinfo(np.int64).max
    best_in = np.full(n, never)
    np.minimum.at(best_in, inverse, bucket)
    # the existing rows, aligned with `uniq`
    has = np.zeros(n, bool)
    old_bucket = np.full(n, never)
    old_sum, old_count = np.zeros(n), np.zeros(n, np.int64)
    if len(existing) and n:
        idx = np.minimum(np.searchsorted(uniq, existing.cells), n - 1)
        ok = uniq[idx] == existing.cells
        has[idx[ok]] = True
        old_bucket[idx[ok]] = existing.bucket[ok]
        old_sum[idx[ok]] = existing.sum_y[ok]
        old_count[idx[ok]] = existing.count[ok]
    best = np.minimum(best_in, old_bucket)
    counted = bucket == best[inverse]
    add_sum = np.bincount(inverse[counted], weights=y[counted], minlength=n)
    add_count = np.bincount(inverse[counted], minlength=n).astype(np.int64)
    keep_old = has & (old_bucket == best)
    changed = add_count > 0
    new_sum = add_sum + np.where(keep_old, old_sum, 0.0)
    new_count = add_count + np.where(keep_old, old_count, 0)
    gone = changed & has
    return LedgerUpdate(
        unlearn=CellExamples(uniq[gone], old_bucket[gone], old_sum[gone], old_count[gone]),
        learn=CellExamples(uniq[changed], best[changed], new_sum[changed], new_count[changed]),
        new_cells=int((changed & ~has).sum()),
        replaced=int((changed & has & ~keep_old).sum()),
        averaged=int(add_count[keep_old].sum()),
        ignored_farther=int((~counted).sum()),
    )
