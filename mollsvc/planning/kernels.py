"""Compiled kernels of the grid search (numba): Dijkstra over flat cell indices with a
bucket queue or a 4-ary heap, and the path trace-back.

Internal to `mollsvc.planning`: callers pass flat C-order arrays and validated arguments.
A flat index is row * cols + col on the (rows, cols) grid. `parent` holds per cell SETTLED
(bit 7) once its cost is final, and in bits 0-4 one plus the index of the step that
entered it (0 for the start and for cells never reached).

Bucket queue (Dial's algorithm with buckets narrower than the cheapest step): every cell
in the lowest non-empty bucket is final, because a step out of it costs more than the
bucket is wide and so lands in a later bucket. Cells are settled in bucket order, not in
exact key order, yet each cell's cost is the minimum over the same candidate steps as in
Dijkstra with a heap, so the costs are the same numbers. Push and pop are O(1).

Whole-array passes stay in numpy: on this project's AMD (znver4) machines LLVM's loop
vectoriser miscompiled a plain masked-store loop over these arrays (numba 0.65-0.68).
"""

from __future__ import annotations

import numpy as np
from numba import njit

SETTLED = 0x80
DIRECTION_MASK = 0x1F
_INITIAL_QUEUE = 1 << 16


@njit(cache=True, nogil=True)
def _expand(
    u, r, c, cost, blocked, rows, cols, reach, d_row, d_col, d_flat, half, dist, parent, out
):
    """Relax the steps out of the settled cell u at row r, col c; writes the improved
    cells to `out` and returns how many there are."""
    has_mask = blocked.size > 0
    g = dist[u]
    cu = np.float64(cost[u])
    interior = reach <= r < rows - reach and reach <= c < cols - reach
    count = 0
    for k in range(d_row.size):
        nr, nc = r + d_row[k], c + d_col[k]
        if not interior and (nr < 0 or nr >= rows or nc < 0 or nc >= cols):
            continue
        v = u + d_flat[k]
        if parent[v] & SETTLED:
            continue
        cv = np.float64(cost[v])
        if not (cv > 0.0 and cv < np.inf) or (has_mask and blocked[v]):
            continue
        new = g + half[k] * (cu + cv)  # MCP_Geometric's order of operations: same bits
        if new < dist[v]:
            dist[v] = new
            parent[v] = k + 1
            out[count] = v
            count += 1
    return count


@njit(cache=True, nogil=True)
def _outside(r, c, band):
    """Whether cell (r, c) lies outside the rectangle rows [band[0], band[1]) × cols
    [band[2], band[3])."""
    return not (band[0] <= r < band[1] and band[2] <= c < band[3])


@njit(cache=True, nogil=True)
def _steps(d_row, d_col, cols):
    """Flat index offset of each step, and the largest |row| or |col| step."""
    d_flat = d_row.astype(np.int64) * cols + d_col.astype(np.int64)
    reach = 0
    for k in range(d_row.size):
        reach = max(reach, abs(d_row[k]), abs(d_col[k]))
    return d_flat, reach


@njit(cache=True, nogil=True)
def search_buckets(
    cost,
    blocked,
    cols,
    start,
    goal,
    d_row,
    d_col,
    half,
    width,
    n_buckets,
    band,
    stop_at_band,
    dist,
    parent,
):
    """Settle cells from `start` in order of accumulated cost, with a bucket queue.

    cost: flat (rows*cols,) float32/float64, cost per metre; a cell is passable when its
    cost is finite and > 0 and `blocked` (flat bool, or empty for none) is False there.
    Step k moves (d_row[k], d_col[k]) cells and costs half[k] × (cost[u] + cost[v]).
    width: bucket width, below the cheapest step cost; n_buckets: a power of two ≥ the
    dearest step cost / width + 3 (the buckets are reused circularly).
    goal: flat index to stop at once settled, or -1 to settle everything reachable.
    band: (row0, row1, col0, col1) int64; cells outside that rectangle are the band; with
    stop_at_band the search stops once one of them is settled.
    dist: flat float64, all inf on entry; parent: flat uint8, all 0.

    A stop settles the rest of the current bucket first, so that every cell left
    unsettled costs at least as much as every settled one (a bucket's keys lie below
    the next bucket's). Returns the least cost of a settled band cell (inf if none), which
    is then the least of any band cell, the number of cells settled and the largest
    number of queued entries. After a stop, unsettled cells may hold a tentative cost.
    """
    rows = dist.size // cols
    d_flat, reach = _steps(d_row, d_col, cols)
    improved = np.empty(d_row.size, np.int64)
    inverse = 1.0 / width
    wrap = n_buckets - 1
    head = np.full(n_buckets, -1, np.int64)
    tail = np.full(n_buckets, -1, np.int64)
    entry_cell = np.empty(_INITIAL_QUEUE, np.int64)
    entry_next = np.empty(_INITIAL_QUEUE, np.int64)
    free, used, queued, max_queued, settled = -1, 1, 1, 1, 0
    entry_cell[0], entry_next[0], head[0], tail[0] = start, -1, 0, 0
    dist[start] = 0.0
    band_dist = np.inf
    current = 0
    stopping = False
    while queued > 0:
        b = current & wrap
        if head[b] < 0:
            if stopping:
                break
            while head[b] < 0:
                current += 1
                b = current & wrap
        e = head[b]
        head[b] = entry_next[e]
        u = entry_cell[e]
        entry_next[e], free = free, e
        queued -= 1
        if parent[u] & SETTLED:
            continue  # a stale entry: u was settled from an earlier bucket
        parent[u] |= SETTLED
        settled += 1
        r = u // cols
        c = u - r * cols
        if _outside(r, c, band):
            band_dist = min(band_dist, dist[u])
            stopping |= stop_at_band
        stopping |= u == goal
        if stopping:
            continue  # finish the bucket: its cells are final, their steps are not needed
        count = _expand(
            u,
            r,
            c,
            cost,
            blocked,
            rows,
            cols,
            reach,
            d_row,
            d_col,
            d_flat,
            half,
            dist,
            parent,
            improved,
        )
        for i in range(count):
            v = improved[i]
            if free >= 0:
                e, free = free, entry_next[free]
            else:
                if used == entry_cell.size:
                    entry_cell = _grown(entry_cell, used)
                    entry_next = _grown(entry_next, used)
                e = used
                used += 1
            bv = max(np.int64(dist[v] * inverse), current) & wrap
            entry_cell[e], entry_next[e] = v, -1
            if head[bv] < 0:
                head[bv] = e
            else:
                entry_next[tail[bv]] = e
            tail[bv] = e
            queued += 1
        max_queued = max(max_queued, queued)
    return band_dist, settled, max_queued


@njit(cache=True, nogil=True)
def search_heap(
    cost, blocked, cols, start, goal, d_row, d_col, half, band, stop_at_band, dist, parent
):
    """`search_buckets` with a 4-ary min-heap (lazy deletion) instead of buckets: for cost
    ranges too wide for a bucket queue. Same arguments (less the bucket ones) and result;
    cells are settled in exact cost order, so a stop is immediate."""
    rows = dist.size // cols
    d_flat, reach = _steps(d_row, d_col, cols)
    improved = np.empty(d_row.size, np.int64)
    keys = np.empty(_INITIAL_QUEUE, np.float64)
    cells = np.empty(_INITIAL_QUEUE, np.int64)
    dist[start] = 0.0
    keys[0], cells[0] = 0.0, start
    size, max_size, settled = 1, 1, 0
    band_dist = np.inf
    while size > 0:
        u, size = _heap_pop(keys, cells, size)
        if parent[u] & SETTLED:
            continue  # a stale entry: u was settled from a smaller key
        parent[u] |= SETTLED
        settled += 1
        r = u // cols
        c = u - r * cols
        if _outside(r, c, band):
            band_dist = min(band_dist, dist[u])
            if stop_at_band:
                break
        if u == goal:
            break
        count = _expand(
            u,
            r,
            c,
            cost,
            blocked,
            rows,
            cols,
            reach,
            d_row,
            d_col,
            d_flat,
            half,
            dist,
            parent,
            improved,
        )
        for i in range(count):
            if size == keys.size:
                keys = _grown(keys, size)
                cells = _grown(cells, size)
            _heap_push(keys, cells, size, dist[improved[i]], improved[i])
            size += 1
        max_size = max(max_size, size)
    return band_dist, settled, max_size


@njit(cache=True, nogil=True)
def _grown(values, size):
    """A copy of values[:size] in an array twice as long."""
    out = np.empty(2 * values.size, values.dtype)
    out[:size] = values[:size]
    return out


@njit(cache=True, nogil=True)
def _heap_push(keys, cells, size, key, cell):
    """Insert (key, cell) into the heap of `size` entries (room for one more)."""
    i = size
    while i > 0:
        up = (i - 1) >> 2
        if keys[up] <= key:
            break
        keys[i] = keys[up]
        cells[i] = cells[up]
        i = up
    keys[i] = key
    cells[i] = cell


@njit(cache=True, nogil=True)
def _heap_pop(keys, cells, size):
    """Remove the smallest entry of a non-empty heap; returns its cell and the new size."""
    top = cells[0]
    size -= 1
    key, cell = keys[size], cells[size]
    i = 0
    while True:
        first = 4 * i + 1
        if first >= size:
            break
        best = first
        for child in range(first + 1, min(first + 4, size)):
            if keys[child] < keys[best]:
                best = child
        if keys[best] >= key:
            break
        keys[i] = keys[best]
        cells[i] = cells[best]
        i = best
    keys[i] = key
    cells[i] = cell
    return top, size


@njit(cache=True, nogil=True)
def trace(parent, cols, goal, d_row, d_col):
    """(n, 2) int64 rows, cols of the path from the start to the settled `goal`."""
    d_flat, _ = _steps(d_row, d_col, cols)
    count = 1
    v = goal
    while parent[v] & DIRECTION_MASK:
        v -= d_flat[(parent[v] & DIRECTION_MASK) - 1]
        count += 1
    path = np.empty((count, 2), np.int64)
    v = goal
    for i in range(count - 1, -1, -1):
        path[i, 0] = v // cols
        path[i, 1] = v % cols
        if i:
            v -= d_flat[(parent[v] & DIRECTION_MASK) - 1]
    return path
