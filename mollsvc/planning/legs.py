"""Planning one leg on a crop of a large cost grid, growing the crop until the result is
provably the same as on the whole grid (pure: costs come from an array or a callable).

Frames: (row, col) cells of the whole grid; a `Crop` is a window of it. Costs per metre,
accumulated costs in cost × metres, as in `mollsvc.planning.grid_paths`.

Why a crop's answer can be trusted: any path that leaves the crop must first reach a cell
of its edge band (the outer `reach` rows and columns on sides that are not the grid's
own; reach = the longest step, 1 or 2 cells) through the crop, and must end by coming
back through the band to the goal. So it costs at least S + G, where S and G are the
least in-crop costs from the start and from the goal to any band cell. When the best
in-crop path costs ≤ S + G, no path through the rest of the grid is cheaper. A path that
merely avoids the crop edge proves nothing (a cheap road just outside may be better), so
that is not the test used here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from mollsvc.planning.grid_paths import GridPath, GridSearch, NoPath, offsets, require_on_grid

CostReader = Callable[[int, int, int, int], ArrayLike]
"""(row0, col0, rows, cols) → the (rows, cols) costs per metre of that window."""


class Crop(NamedTuple):
    """A window of the grid: rows [row0, row0 + rows) × cols [col0, col0 + cols)."""

    row0: int
    col0: int
    rows: int
    cols: int


@dataclass(frozen=True)
class Leg:
    """A planned leg: `path` in whole-grid (row, col) cells with its cost (cost × metres),
    the `crop` it was proven on and how many crops were tried (`attempts`)."""

    path: GridPath
    crop: Crop
    attempts: int


def plan_leg(
    costs: ArrayLike | CostReader,
    start: tuple[int, int],
    goal: tuple[int, int],
    margin_cells: int,
    *,
    shape: tuple[int, int] | None = None,
    connectivity: int = 8,
    resolution: float = 1.0,
) -> Leg:
    """The least-cost path from `start` to `goal` (row, col), planned on crops.

    costs: the whole (rows, cols) grid of costs per metre, or a `CostReader` with `shape`
    = (rows, cols) of the grid; impassable cells are NaN, inf or ≤ 0. The first crop is
    the bounding box of start and goal grown by `margin_cells` on each side (clipped to
    the grid); while the crop's answer cannot be proven global (module docstring) the
    margin is doubled and the leg planned again, at the latest on the whole grid. The
    cost equals `least_cost_path` on the whole grid; among paths of equal cost the one
    returned may differ.
    Raises InvalidEndpoint for an endpoint off the grid or impassable, NoPath when the goal
    cannot be reached.
    """
    read, grid_shape = _reader(costs, shape)
    if margin_cells < 0:
        raise ValueError(f"margin_cells must be ≥ 0, got {margin_cells}")
    start = require_on_grid(start, grid_shape, "start")
    goal = require_on_grid(goal, grid_shape, "goal")
    reach = int(np.abs(offsets(connectivity)).max())
    margin, attempts = margin_cells, 0
    while True:
        attempts += 1
        crop = crop_around(start, goal, margin, grid_shape)
        search = GridSearch(read(crop), connectivity=connectivity, resolution=resolution)
        path = _plan_in_crop(search, crop, start, goal, _interior(crop, grid_shape, reach))
        if path is not None:
            return Leg(path, crop, attempts)
        margin = max(2 * margin, 1)


def crop_around(
    start: tuple[int, int], goal: tuple[int, int], margin: int, shape: tuple[int, int]
) -> Crop:
    """The bounding box of two (row, col) cells grown by `margin` cells, clipped to the
    (rows, cols) grid `shape`."""
    row0 = max(min(start[0], goal[0]) - margin, 0)
    col0 = max(min(start[1], goal[1]) - margin, 0)
    row1 = min(max(start[0], goal[0]) + margin + 1, shape[0])
    col1 = min(max(start[1], goal[1]) + margin + 1, shape[1])
    return Crop(row0, col0, row1 - row0, col1 - col0)


def _reader(
    costs: ArrayLike | CostReader, shape: tuple[int, int] | None
) -> tuple[Callable[[Crop], ArrayLike], tuple[int, int]]:
    """A function reading a crop's costs, and the grid's (rows, cols)."""
    if callable(costs):
        if shape is None:
            raise ValueError("shape=(rows, cols) of the grid is needed with a cost reader")
        grid_shape = (int(shape[0]), int(shape[1]))

        def read(crop: Crop) -> ArrayLike:
            window = np.asarray(costs(*crop))
            if window.shape != (crop.rows, crop.cols):
                raise ValueError(
                    f"the cost reader returned shape {window.shape} for {crop}, "
                    f"expected {(crop.rows, crop.cols)}"
                )
            return window

        return read, grid_shape
    grid = np.asarray(costs)
    if grid.ndim != 2:
        raise ValueError(f"costs must be a (rows, cols) array or a reader, got {grid.shape}")

    def read_array(crop: Crop) -> ArrayLike:
        return grid[crop.row0 : crop.row0 + crop.rows, crop.col0 : crop.col0 + crop.cols]

    return read_array, grid.shape


def _interior(crop: Crop, shape: tuple[int, int], reach: int) -> tuple[int, int, int, int]:
    """The crop's cells off its edge band, (row0, row1, col0, col1) in crop frame; the band
    lies only along crop sides that are not sides of the grid."""
    row0 = reach if crop.row0 > 0 else 0
    col0 = reach if crop.col0 > 0 else 0
    row1 = crop.rows - reach if crop.row0 + crop.rows < shape[0] else crop.rows
    col1 = crop.cols - reach if crop.col0 + crop.cols < shape[1] else crop.cols
    return row0, row1, col0, col1


def _plan_in_crop(
    search: GridSearch,
    crop: Crop,
    start: tuple[int, int],
    goal: tuple[int, int],
    interior: tuple[int, int, int, int],
) -> GridPath | None:
    """The leg planned in the crop, in whole-grid cells, or None when the crop cannot
    prove its answer global; NoPath when it proves the goal unreachable."""
    s = search.cell((start[0] - crop.row0, start[1] - crop.col0), "start")
    g = search.cell((goal[0] - crop.row0, goal[1] - crop.col0), "goal")
    start_band = search.run(s, g, band=interior)
    total = float(search.dist[g])
    path = search.path(g) if total < np.inf else None
    if total > start_band:
        goal_band = search.run(g, band=interior, stop_at_band=True)
        if total > start_band + goal_band:
            return None
    if path is None:
        raise NoPath(f"goal {tuple(goal)} cannot be reached from start {tuple(start)}")
    return GridPath(path.cells + np.array([crop.row0, crop.col0]), path.cost)
