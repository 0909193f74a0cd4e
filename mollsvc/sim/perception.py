"""Simulated onboard perception: noisy cost estimates of the cells around the vehicle.

Every tick the sensor rates each scene cell whose centre lies within `range_m` of the
vehicle. An estimate is the cell's true cost, except that with probability
p(r) = misclass_at_0 + misclass_per_m·r the cell's class is redrawn uniformly among the
world's classes (so it may come out right), times multiplicative log-normal noise
exp(N(0, σ(r)²)), σ(r) = noise_at_0 + noise_per_m·r (r: range in metres). Output rows are
what the real vehicle sends: [x, y, cost, range_m] in the scene CRS.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from mollsvc.costs import COST_MAX, COST_MIN
from mollsvc.sim.world import World


@dataclass(frozen=True)
class Perception:
    """range_m: sensor range (m); noise_*: σ of ln cost at 0 m and its growth per metre;
    misclass_*: probability of a wrong class at 0 m and its growth per metre."""

    range_m: float = 15.0
    noise_at_0: float = 0.1
    noise_per_m: float = 0.02
    misclass_at_0: float = 0.01
    misclass_per_m: float = 0.004

    def sigma(self, r: NDArray) -> NDArray:
        return self.noise_at_0 + self.noise_per_m * np.asarray(r)

    def misclass(self, r: NDArray) -> NDArray:
        return np.clip(self.misclass_at_0 + self.misclass_per_m * np.asarray(r), 0.0, 1.0)


@dataclass
class Sensor:
    """Perception on one world: `sense(x, y, rng)` → rows (n, 4) [x, y, cost, range_m]."""

    world: World
    model: Perception

    @cached_property
    def _footprint(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        reach = int(np.ceil(self.model.range_m / self.world.grid.resolution)) + 1
        dr, dc = np.mgrid[-reach : reach + 1, -reach : reach + 1]
        return dr.ravel(), dc.ravel()

    def cells(self, x: float, y: float) -> tuple[NDArray, NDArray, NDArray]:
        """Rows, cols and ranges (m) of the grid cells whose centres are within range."""
        grid = self.world.grid
        r0, c0 = grid.xy_to_rowcol(np.array([x]), np.array([y]))
        dr, dc = self._footprint
        rows, cols = r0[0] + dr, c0[0] + dc
        inside = grid.contains(rows, cols)
        rows, cols = rows[inside], cols[inside]
        cx, cy = grid.rowcol_to_xy(rows, cols)
        rng_m = np.hypot(cx - x, cy - y)
        near = rng_m <= self.model.range_m
        return rows[near], cols[near], rng_m[near]

    def sense(self, x: float, y: float, rng: np.random.Generator) -> NDArray[np.float64]:
        """One tick's estimates at vehicle position (x, y) metres."""
        rows, cols, r = self.cells(x, y)
        costs = np.asarray(self.world.class_costs, np.float64)
        known = np.flatnonzero(np.isfinite(costs))
        wrong = rng.random(len(r)) < self.model.misclass(r)
        cls = np.where(
            wrong, known[rng.integers(0, len(known), len(r))], self.world.classes[rows, cols]
        )
        base = costs[cls]
        cost = base * np.exp(rng.normal(0.0, 1.0, len(r)) * self.model.sigma(r))
        cost = np.clip(cost, COST_MIN, COST_MAX)
        cx, cy = self.world.grid.rowcol_to_xy(rows, cols)
        return np.stack([cx, cy, cost, r], axis=1)
