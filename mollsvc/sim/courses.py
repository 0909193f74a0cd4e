"""Seeded courses: start/goal pairs on drivable cells, at least a set distance apart, joined
on the true map (never hand-picked)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mollsvc.planning import cost_to_go
from mollsvc.sim.planner import block_max
from mollsvc.sim.world import LETHAL_COST, World

DRIVABLE_MAX_COST = 48.0
"""Courses start and end on cells no worse than low vegetation."""


@dataclass(frozen=True)
class Course:
    """start, goal: (x, y) metres in the scene CRS; index: its number in the draw."""

    index: int
    start: tuple[float, float]
    goal: tuple[float, float]

    @property
    def length_m(self) -> float:
        return float(np.hypot(self.goal[0] - self.start[0], self.goal[1] - self.start[1]))


def draw_courses(
    world: World,
    n: int,
    seed: int = 0,
    min_distance_m: float = 200.0,
    margin_m: float = 10.0,
    max_distance_m: float = float("inf"),
    max_tries: int = 10_000,
) -> list[Course]:
    """n courses: starts and goals drawn uniformly (seeded) among drivable cells at least
    `margin_m` from the scene edge, `min_distance_m` to `max_distance_m` apart (straight
    line), and connected
    through passable cells on the true map (checked on a 1 m grid)."""
    grid = world.grid
    res = grid.resolution
    edge = int(np.ceil(margin_m / res))
    drivable = world.cost <= DRIVABLE_MAX_COST
    drivable[:edge, :] = drivable[-edge:, :] = False
    drivable[:, :edge] = drivable[:, -edge:] = False
    rows, cols = np.nonzero(drivable)
    if not len(rows):
        raise ValueError("the world has no drivable cells away from its edges")
    factor = max(1, round(1.0 / res))
    coarse = block_max(world.cost, factor, LETHAL_COST).astype(np.float64)
    coarse[coarse >= LETHAL_COST] = np.inf
    rng = np.random.default_rng(seed)
    courses: list[Course] = []
    reach: dict[tuple[int, int], np.ndarray] = {}
    for _ in range(max_tries):
        if len(courses) == n:
            return courses
        a, b = rng.integers(0, len(rows), 2)
        ra, ca, rb, cb = rows[a], cols[a], rows[b], cols[b]
        if not min_distance_m <= np.hypot(ra - rb, ca - cb) * res <= max_distance_m:
            continue
        start_cell = (int(ra) // factor, int(ca) // factor)
        if not np.isfinite(coarse[start_cell]):
            continue
        if start_cell not in reach:
            reach[start_cell] = np.isfinite(cost_to_go(coarse, start_cell))
        if not reach[start_cell][int(rb) // factor, int(cb) // factor]:
            continue
        (xa, xb), (ya, yb) = grid.rowcol_to_xy(np.array([ra, rb]), np.array([ca, cb]))
        courses.append(Course(len(courses), (float(xa), float(ya)), (float(xb), float(yb))))
    raise ValueError(
        f"found {len(courses)} of {n} courses ≥ {min_distance_m} m apart in {max_tries} draws"
    )
