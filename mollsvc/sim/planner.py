"""The simulated vehicle's planning map: what it believes each place costs, in order of trust.

Frames: a planning grid of `factor`×`factor` blocks of scene cells (planning cell (i, j)
covers scene rows i·f … i·f+f-1, cols j·f …). A planning cell's cost is the largest of
its scene cells' costs (conservative: one lethal scene cell blocks the block). Layers:
1. perceived — the closest-range estimate seen so far (any sub-cell);
2. prior — the mission's prior where it is confident (or the true map, for the oracle);
3. default_cost — everywhere else (what a vehicle without a prior assumes).
Perceived costs at or above `blocked_above` are impassable; the prior never blocks (a
prediction can be wrong), it only makes cells expensive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mollsvc.costs import COST_MAX
from mollsvc.planning import InvalidEndpoint, NoPath, least_cost_path
from tiles.grid import GridSpec


def block_max(values: NDArray, factor: int, fill: float) -> NDArray:
    """(rows, cols) → (ceil(rows/f), ceil(cols/f)) maxima of f×f blocks, padding with fill."""
    rows, cols = values.shape
    h, w = -(-rows // factor), -(-cols // factor)
    padded = np.full((h * factor, w * factor), fill, values.dtype)
    padded[:rows, :cols] = values
    return padded.reshape(h, factor, w, factor).max(axis=(1, 3))


@dataclass
class PlanningMap:
    """grid: the scene grid; factor: scene cells per planning cell along each axis."""

    grid: GridSpec
    factor: int
    default_cost: float = 48.0
    blocked_above: float = 30000.0
    perceived: NDArray[np.float32] = field(init=False)
    perceived_range: NDArray[np.float32] = field(init=False)
    prior: NDArray[np.float32] = field(init=False)
    version: int = 0

    def __post_init__(self) -> None:
        self.shape = (-(-self.grid.height // self.factor), -(-self.grid.width // self.factor))
        self.perceived = np.full(self.shape, np.nan, np.float32)
        self.perceived_range = np.full(self.shape, np.inf, np.float32)
        self.prior = np.full(self.shape, np.nan, np.float32)  # NaN: not confident
        self.resolution = self.grid.resolution * self.factor

    # --- frames ---------------------------------------------------------------------------

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        r, c = self.grid.xy_to_rowcol(np.array([x]), np.array([y]))
        return int(r[0]) // self.factor, int(c[0]) // self.factor

    def centre(self, cells: NDArray) -> NDArray[np.float64]:
        """(n, 2) planning cells → (n, 2) x, y metres of their centres."""
        f, t = self.factor, self.grid.transform
        x = t.c + (cells[:, 1] * f + f / 2) * t.a
        y = t.f + (cells[:, 0] * f + f / 2) * t.e
        return np.stack([x, y], axis=1)

    # --- layers ---------------------------------------------------------------------------

    def add_perception(self, rows: NDArray, cols: NDArray, cost: NDArray, rng_m: NDArray) -> None:
        """Scene cells (rows, cols) estimated at cost from range rng_m (m), each once: a
        planning cell all of whose sub-cells were seen takes their largest estimate, when
        its closest range is no farther than what it holds."""
        if not len(rows):
            return
        i, j = rows // self.factor, cols // self.factor
        flat = i * self.shape[1] + j
        order = np.lexsort((-cost, rng_m, flat))  # per cell: closest first, then costliest
        flat, cost, rng_m = flat[order], cost[order], rng_m[order]
        first = np.r_[True, flat[1:] != flat[:-1]]
        starts = np.flatnonzero(first)
        cells, near = flat[first], rng_m[first]
        worst = np.maximum.reduceat(cost, starts)
        # only blocks seen whole this tick (a part's maximum could hide an obstacle)
        seen = np.diff(np.r_[starts, len(flat)])
        ci, cj = np.divmod(cells, self.shape[1])
        f = self.factor
        size = np.minimum(f, self.grid.height - ci * f) * np.minimum(f, self.grid.width - cj * f)
        held = self.perceived_range.reshape(-1)[cells]
        take = (near <= held + 0.5 * self.resolution) & (seen == size)
        cells, worst = cells[take], worst[take]
        before = self._effective(cells)
        self.perceived.reshape(-1)[cells] = worst
        self.perceived_range.reshape(-1)[cells] = np.minimum(near[take], held[take])
        self._changed(before, self._effective(cells))

    def _effective(self, flat: NDArray) -> NDArray:
        """The planning cost of flat cell indices (blocked = inf), as `plan_cost`."""
        perceived = self.perceived.reshape(-1)[flat]
        prior = self.prior.reshape(-1)[flat]
        cost = np.where(
            np.isfinite(perceived),
            perceived,
            np.where(np.isfinite(prior), prior, self.default_cost),
        )
        return np.where(perceived >= self.blocked_above, np.inf, cost)

    def _changed(self, before: NDArray, after: NDArray) -> None:
        """Bump `version` (the planner re-plans on it) only if a planning cost changed."""
        if not np.array_equal(before, after):
            self.version += 1

    def mark_lethal(self, x: float, y: float) -> None:
        """What the operator reports after an intervention: this cell is impassable."""
        i, j = self.cell_of(x, y)
        self.perceived[i, j] = COST_MAX
        self.perceived_range[i, j] = 0.0
        self.version += 1

    def reveal(self, true_cost: NDArray, x: float, y: float, radius_m: float) -> None:
        """Set perceived = truth within radius_m of (x, y) (an operator's guidance)."""
        i0, j0 = self.cell_of(x, y)
        reach = int(radius_m / self.resolution) + 1
        truth = block_max(true_cost, self.factor, COST_MAX)
        ii, jj = np.mgrid[
            max(i0 - reach, 0) : min(i0 + reach + 1, self.shape[0]),
            max(j0 - reach, 0) : min(j0 + reach + 1, self.shape[1]),
        ]
        self.perceived[ii, jj] = truth[ii, jj]
        self.perceived_range[ii, jj] = 0.0
        self.version += 1

    def set_prior(
        self, row0: int, col0: int, cost: NDArray[np.floating], confident: NDArray[np.bool_]
    ) -> None:
        """A prior patch on the scene grid at (row0, col0): planning cells wholly inside it
        take its block maximum where every sub-cell is confident, else lose their prior."""
        f = self.factor
        i0, j0 = max(-(-row0 // f), 0), max(-(-col0 // f), 0)
        i1 = min((row0 + cost.shape[0]) // f, self.grid.height // f)
        j1 = min((col0 + cost.shape[1]) // f, self.grid.width // f)
        if i1 <= i0 or j1 <= j0:
            return
        r0, c0 = i0 * f - row0, j0 * f - col0
        block = cost[r0 : r0 + (i1 - i0) * f, c0 : c0 + (j1 - j0) * f]
        ok = confident[r0 : r0 + (i1 - i0) * f, c0 : c0 + (j1 - j0) * f] & np.isfinite(block)
        shape = (i1 - i0, f, j1 - j0, f)
        worst = np.where(ok, block, 0).reshape(shape).max(axis=(1, 3))
        all_ok = ok.reshape(shape).all(axis=(1, 3))
        ii, jj = np.mgrid[i0:i1, j0:j1]
        flat = (ii * self.shape[1] + jj).ravel()
        before = self._effective(flat)
        self.prior[i0:i1, j0:j1] = np.where(all_ok, worst, np.nan)
        self._changed(before, self._effective(flat))

    def set_prior_everywhere(self, cost: NDArray[np.floating]) -> None:
        """The whole scene's prior, all confident (the oracle: cost = the truth)."""
        self.prior = block_max(cost.astype(np.float32), self.factor, COST_MAX)
        self.version += 1

    # --- planning -------------------------------------------------------------------------

    def plan_cost(self) -> NDArray[np.float64]:
        """Cost per metre of each planning cell; inf = impassable."""
        known = np.isfinite(self.perceived)
        cost = np.where(
            known,
            self.perceived,
            np.where(np.isfinite(self.prior), self.prior, self.default_cost),
        ).astype(np.float64)
        cost[known & (self.perceived >= self.blocked_above)] = np.inf
        return cost

    def plan(self, start: tuple[int, int], goal: tuple[int, int]) -> NDArray[np.int64] | None:
        """Planning cells (n, 2) of the least-cost path, None if there is none."""
        cost = self.plan_cost()
        if not np.isfinite(cost[start]):
            cost[start] = COST_MAX  # standing on a cell believed impassable: leave it
        try:
            return least_cost_path(cost, start, goal, resolution=self.resolution).cells
        except (InvalidEndpoint, NoPath):
            return None
