"""Exact minimum-cost paths on a cost grid, 8- or 16-connected (pure arrays, no I/O).

Frames and units: cells are (row, col) on the (rows, cols) grid, row 0 at the top. A cell's
cost is a cost per metre (e.g. the traversal-cost distance ratio); `resolution` is the cell
size in metres, so accumulated costs are in cost × metres (cost × cells at resolution 1).

Path-cost convention — the same as `skimage.graph.MCP_Geometric`: a step from cell u to a
neighbour v costs its length × (cost[u] + cost[v]) / 2, with lengths 1, √2 and, for the
16-connected knight moves (±1, ±2) and (±2, ±1), √5 cells. A knight move sees only its two
end cells, not the cells it passes over (MCP_Geometric's convention: a one-cell-thick
wall can be jumped); likewise a diagonal step may pass between two impassable cells.

Impassable cells: cost NaN, ±inf or ≤ 0, or True in `blocked`. MCP_Geometric agrees for
inf and negative costs; it treats 0 as free travel and has no defined result for NaN.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mollsvc.planning import kernels

CONNECTIVITIES = (8, 16)

_KING = [(dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)]
_KNIGHT = [(-2, -1), (-2, 1), (-1, -2), (-1, 2), (1, -2), (1, 2), (2, -1), (2, 1)]
MAX_BUCKETS = 1 << 20
"""Largest bucket queue (8 MiB of heads); wider cost ranges use the heap."""
_BUCKET_MARGIN = 2.0**-8
"""Buckets are this much narrower than the cheapest step, so that rounding in a key's
bucket index can never put a step's end in the bucket it starts from."""
_BUCKET_INDEX_LIMIT = 2.0**42
"""Bucket indices stay below this (far below 2⁵¹ × margin, where a float64 index could be
off by more than the margin); larger problems use the heap."""


class InvalidEndpoint(ValueError):
    """A start or goal cell outside the grid or on an impassable cell."""


class NoPath(Exception):
    """The goal cannot be reached from the start through passable cells."""


class GridPath(NamedTuple):
    """A least-cost path: `cells` (n, 2) int64 rows, cols from start to goal (both
    included), and its accumulated `cost` (cost × metres)."""

    cells: NDArray[np.int64]
    cost: float


def offsets(connectivity: int) -> NDArray[np.int64]:
    """(k, 2) int64 row, col steps of the neighbourhood (k = 8 or 16), in the order used
    for tie-breaking; the first 8 are MCP_Geometric's `fully_connected=True` offsets."""
    if connectivity not in CONNECTIVITIES:
        raise ValueError(f"connectivity must be one of {CONNECTIVITIES}, got {connectivity!r}")
    steps = _KING if connectivity == 8 else _KING + _KNIGHT
    return np.array(steps, np.int64)


def step_lengths(connectivity: int, resolution: float) -> NDArray[np.float64]:
    """(k,) float64 length of each step in metres, computed as MCP_Geometric does
    (√Σ (resolution · offset)²) so that equal paths give bit-identical costs."""
    if not (np.isfinite(resolution) and resolution > 0):
        raise ValueError(f"resolution must be a finite cell size > 0 m, got {resolution!r}")
    sampling = np.array([resolution, resolution], np.float64)
    return np.sqrt(np.sum((sampling * offsets(connectivity)) ** 2, axis=1))


def require_on_grid(rowcol: tuple[int, int], shape: tuple[int, int], name: str) -> tuple[int, int]:
    """(row, col) as ints; InvalidEndpoint naming `name` if it is off the (rows, cols) grid."""
    row, col = (int(v) for v in rowcol)
    if not (0 <= row < shape[0] and 0 <= col < shape[1]):
        raise InvalidEndpoint(
            f"{name} (row {row}, col {col}) is outside the {shape[0]}×{shape[1]} grid"
        )
    return row, col


def cost_to_go(
    cost: ArrayLike,
    start: tuple[int, int],
    goal: tuple[int, int] | None = None,
    *,
    connectivity: int = 8,
    resolution: float = 1.0,
    blocked: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Least accumulated cost from `start` to every cell, (rows, cols) float64.

    cost: (rows, cols) cost per metre; start, goal: (row, col); resolution: cell size, m.
    Values are cost × metres, inf where unreachable. With a goal, the search stops soon
    after the goal's cost is final: every cell cheaper than the goal has its cost, cells
    not settled by then (dearer, or tied) are inf, as in MCP_Geometric.find_costs(ends=…).
    Raises InvalidEndpoint for an endpoint off the grid or impassable.
    """
    search = GridSearch(cost, connectivity=connectivity, resolution=resolution, blocked=blocked)
    start_cell = search.cell(start, "start")
    goal_cell = -1 if goal is None else search.cell(goal, "goal")
    search.run(start_cell, goal_cell)
    return search.dist.reshape(search.shape)


def least_cost_path(
    cost: ArrayLike,
    start: tuple[int, int],
    goal: tuple[int, int],
    *,
    connectivity: int = 8,
    resolution: float = 1.0,
    blocked: ArrayLike | None = None,
) -> GridPath:
    """The least-cost path from `start` to `goal` (row, col) and its cost (cost × metres).

    cost: (rows, cols) cost per metre; resolution: cell size, m. Among paths of equal cost
    the one returned depends on the search order. Raises InvalidEndpoint for an endpoint
    off the grid or impassable, NoPath when the goal cannot be reached.
    """
    search = GridSearch(cost, connectivity=connectivity, resolution=resolution, blocked=blocked)
    start_cell, goal_cell = search.cell(start, "start"), search.cell(goal, "goal")
    search.run(start_cell, goal_cell)
    return search.path(goal_cell)


def path_cost(cost: ArrayLike, cells: ArrayLike, resolution: float = 1.0) -> float:
    """The cost (cost × metres) of a path through `cells` (n, 2) (row, col), each step to a
    neighbour, on `cost` (rows, cols) per metre, by this module's convention: a step u → v
    costs its length × (cost[u] + cost[v]) / 2 (inf through an impassable cell's inf)."""
    cells = np.asarray(cells)
    weight = np.asarray(cost, np.float64)[cells[:, 0], cells[:, 1]]
    steps = np.hypot(*np.diff(cells, axis=0).T) * resolution
    return float(np.sum(steps * (weight[1:] + weight[:-1]) / 2))


class GridSearch:
    """One validated search problem on a cost grid, and the arrays of its last run.

    cost: (rows, cols) cost per metre (float32 and float64 are used in place, other real
    dtypes converted to float64); blocked: optional (rows, cols) bool, True = impassable.
    After `run`: `dist` flat (rows*cols,) float64 accumulated cost (cost × metres, inf
    where not settled), `settled` the number of cells settled, `queue` "buckets" or
    "heap" (the priority queue used) and `max_queued` its largest length.
    """

    def __init__(
        self,
        cost: ArrayLike,
        *,
        connectivity: int = 8,
        resolution: float = 1.0,
        blocked: ArrayLike | None = None,
    ) -> None:
        self.cost = _flat_cost(cost)
        self.shape: tuple[int, int] = np.shape(cost)
        self.blocked = self._mask(blocked)
        steps = offsets(connectivity)
        self.d_row, self.d_col = steps[:, 0].copy(), steps[:, 1].copy()
        self.half = 0.5 * step_lengths(connectivity, resolution)
        self.dist = np.empty(0)
        self.parent = np.empty(0, np.uint8)
        self.settled = 0
        self.queue = ""
        self.max_queued = 0

    def _mask(self, blocked: ArrayLike | None) -> NDArray[np.bool_]:
        if blocked is None:
            return np.zeros(0, np.bool_)
        mask = np.asarray(blocked)
        if mask.shape != self.shape:
            raise ValueError(f"blocked must have the cost's shape {self.shape}, got {mask.shape}")
        return np.ascontiguousarray(mask, np.bool_).reshape(-1)

    def cell(self, rowcol: tuple[int, int], name: str) -> int:
        """Flat index of (row, col), checked to be on the grid and passable."""
        row, col = require_on_grid(rowcol, self.shape, name)
        index = row * self.shape[1] + col
        value = float(self.cost[index])
        masked = self.blocked.size > 0 and bool(self.blocked[index])
        if not (0 < value < np.inf) or masked:
            reason = "blocked" if masked else f"cost {value}"
            raise InvalidEndpoint(
                f"{name} (row {row}, col {col}) is impassable ({reason}); endpoints need a "
                "finite cost > 0 and no block"
            )
        return index

    def run(
        self,
        start: int,
        goal: int = -1,
        *,
        band: tuple[int, int, int, int] | None = None,
        stop_at_band: bool = False,
    ) -> float:
        """Settle cells from the flat index `start`, until `goal` if it is ≥ 0.

        band: (row0, row1, col0, col1); the cells outside rows [row0, row1) × cols
        [col0, col1) are the band, and with stop_at_band the search stops once one of them
        is settled. Every cell left unsettled by a stop costs at least as much as every
        settled one and becomes inf. Returns the least accumulated cost of a settled band
        cell, which is then the least of any band cell (inf if none was settled).
        """
        rows, cols = self.shape
        self.dist = np.full(rows * cols, np.inf)
        self.parent = np.zeros(rows * cols, np.uint8)
        rect = np.array(band if band is not None else (0, rows, 0, cols), np.int64)
        common = (self.cost, self.blocked, cols, start, goal, self.d_row, self.d_col, self.half)
        buckets = self._bucket_queue()
        if buckets is None:
            self.queue = "heap"
            result = kernels.search_heap(*common, rect, stop_at_band, self.dist, self.parent)
        else:
            self.queue = "buckets"
            result = kernels.search_buckets(
                *common, *buckets, rect, stop_at_band, self.dist, self.parent
            )
        band_dist, self.settled, self.max_queued = result
        if goal >= 0 or stop_at_band:
            unsettled = self.parent < kernels.SETTLED
            self.dist[unsettled] = np.inf
            self.parent[unsettled] = 0
        return float(band_dist)

    def _bucket_queue(self) -> tuple[float, int] | None:
        """(bucket width, number of buckets) for this grid, or None to use the heap."""
        low, high = self._passable_range()
        if not low < np.inf:
            return None
        cheapest, dearest = 2 * self.half.min() * low, 2 * self.half.max() * high
        width = cheapest * (1.0 - _BUCKET_MARGIN)
        n_buckets = 1 << int(np.ceil(np.log2(dearest / width + 3)))
        # Any key is below (cells × dearest step), i.e. below cells × n_buckets buckets.
        if n_buckets > MAX_BUCKETS or self.cost.size * n_buckets > _BUCKET_INDEX_LIMIT:
            return None
        return float(width), n_buckets

    def _passable_range(self) -> tuple[float, float]:
        """(smallest, largest) passable cost; (inf, -inf) when no cell is passable."""
        passable = (self.cost > 0) & (self.cost < np.inf)  # NaN compares False
        if self.blocked.size:
            passable &= ~self.blocked
        low = self.cost.min(where=passable, initial=np.inf)
        high = self.cost.max(where=passable, initial=-np.inf)
        return float(low), float(high)

    def path(self, goal: int) -> GridPath:
        """The path of the last run to `goal`; NoPath if that run did not settle it."""
        total = float(self.dist[goal])
        if total == np.inf:
            row, col = divmod(goal, self.shape[1])
            raise NoPath(f"goal (row {row}, col {col}) cannot be reached from the start")
        cells = kernels.trace(self.parent, self.shape[1], goal, self.d_row, self.d_col)
        return GridPath(cells, total)


def _flat_cost(cost: ArrayLike) -> NDArray[np.floating]:
    """The (rows, cols) cost as a flat C-order float32/float64 array (a view when it can)."""
    grid = np.asarray(cost)
    if grid.ndim != 2 or grid.size == 0:
        raise ValueError(f"cost must be a non-empty (rows, cols) array, got shape {grid.shape}")
    if grid.dtype not in (np.float32, np.float64):
        if not (np.issubdtype(grid.dtype, np.integer) or np.issubdtype(grid.dtype, np.floating)):
            raise ValueError(f"cost must be a real array, got dtype {grid.dtype}")
        grid = grid.astype(np.float64)
    return np.ascontiguousarray(grid).reshape(-1)
