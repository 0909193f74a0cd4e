"""Least-cost grid paths against scikit-image's MCP_Geometric, on random grids and on a cost
map from real Dubai labels; crops that prove their answer; bad inputs.

Reference for 16-connectivity: MCP_Geometric refuses offsets beyond ±1 ("all offset
components must be 0, 1, or -1"), so `mcp_cost_to_go` builds one through MCP's own
constructor, which skips that check and keeps MCP_Geometric's step cost (length × mean of
the two end cells). MCP's constructor also makes the start cost its own cost instead of 0;
the reference subtracts it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from skimage.graph import MCP, MCP_Geometric

from mollsvc.planning import (
    Crop,
    GridSearch,
    InvalidEndpoint,
    NoPath,
    cost_to_go,
    least_cost_path,
    offsets,
    plan_leg,
)

# class → ground-truth cost per metre (../shared/data/README.md; unlabeled as in api_helpers)
DUBAI_COST = {
    "Building": 65535.0,
    "Land (unpaved)": 32.0,
    "Road": 16.0,
    "Vegetation": 10000.0,
    "Water": 65535.0,
    "Unlabeled": 48.0,
}
RTOL = 1e-12


class _MCPGeometricAnyOffsets(MCP_Geometric):
    def __init__(self, costs: np.ndarray, offsets: np.ndarray, sampling: tuple) -> None:
        MCP.__init__(self, costs, offsets=offsets, sampling=sampling)


def mcp_cost_to_go(
    cost: np.ndarray, start: tuple[int, int], connectivity: int, resolution: float = 1.0
) -> np.ndarray:
    """MCP_Geometric's accumulated cost from `start`, (rows, cols), inf where unreachable."""
    sampling = (resolution, resolution)
    if connectivity == 8:
        mcp = MCP_Geometric(cost, fully_connected=True, sampling=sampling)
        return mcp.find_costs([start])[0]
    mcp = _MCPGeometricAnyOffsets(cost, offsets(16), sampling)
    return mcp.find_costs([start])[0] - cost[start]


def random_costs(seed: int, shape: tuple[int, int] = (60, 80)) -> np.ndarray:
    """Costs in [1, 100) per metre with 25 % impassable cells (inf or negative, both of
    which MCP_Geometric skips) and passable corners."""
    rng = np.random.default_rng(seed)
    cost = rng.uniform(1.0, 100.0, shape)
    walls = rng.random(shape) < 0.25
    cost[walls] = np.where(rng.random(shape) < 0.5, np.inf, -1.0)[walls]
    cost[0, 0] = cost[-1, -1] = 1.0
    return cost


def assert_same_costs(ours: np.ndarray, reference: np.ndarray) -> None:
    np.testing.assert_array_equal(np.isfinite(ours), np.isfinite(reference))
    finite = np.isfinite(reference)
    np.testing.assert_allclose(ours[finite], reference[finite], rtol=RTOL, atol=0)


def path_cost(cost: np.ndarray, cells: np.ndarray, resolution: float = 1.0) -> float:
    """Cost of a path recomputed step by step with MCP_Geometric's convention."""
    steps = np.diff(cells, axis=0)
    lengths = resolution * np.hypot(steps[:, 0], steps[:, 1])
    ends = cost[cells[:, 0], cells[:, 1]]
    return float(np.sum(lengths * 0.5 * (ends[:-1] + ends[1:])))


def assert_valid_path(cost, cells, start, goal, connectivity) -> None:
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    allowed = {tuple(step) for step in offsets(connectivity)}
    assert {tuple(step) for step in np.diff(cells, axis=0)} <= allowed
    on_path = cost[cells[:, 0], cells[:, 1]]
    assert np.all(np.isfinite(on_path) & (on_path > 0))


# --- against MCP_Geometric -----------------------------------------------------------------


@pytest.mark.parametrize("connectivity", [8, 16])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cost_to_go_equals_mcp_geometric_on_random_grids(seed: int, connectivity: int) -> None:
    cost = random_costs(seed)
    start = (0, 0) if seed else (30, 40)
    if seed == 0:
        cost[start] = 5.0
    resolution = 0.35 if seed == 2 else 1.0
    ours = cost_to_go(cost, start, connectivity=connectivity, resolution=resolution)
    assert_same_costs(ours, mcp_cost_to_go(cost, start, connectivity, resolution))


@pytest.mark.parametrize("connectivity", [8, 16])
def test_least_cost_path_is_valid_and_costs_what_mcp_geometric_finds(connectivity: int) -> None:
    cost = random_costs(3)
    start, goal = (0, 0), (59, 79)
    path = least_cost_path(cost, start, goal, connectivity=connectivity, resolution=0.5)
    assert_valid_path(cost, path.cells, start, goal, connectivity)
    reference = mcp_cost_to_go(cost, start, connectivity, 0.5)[goal]
    assert path.cost == pytest.approx(reference, rel=RTOL)
    assert path_cost(cost, path.cells, 0.5) == pytest.approx(path.cost, rel=1e-9)


def test_eight_connected_path_is_mcp_geometrics_own_traceback() -> None:
    cost = random_costs(4)
    mcp = MCP_Geometric(cost, fully_connected=True)
    mcp.find_costs([(0, 0)], [(59, 79)])
    path = least_cost_path(cost, (0, 0), (59, 79))
    np.testing.assert_array_equal(path.cells, np.array(mcp.traceback((59, 79))))


def test_wide_cost_ranges_use_the_heap_and_still_equal_mcp_geometric() -> None:
    rng = np.random.default_rng(5)
    cost = 10.0 ** rng.uniform(-3, 6, (50, 70))  # a 10⁹ range: too many buckets
    search = GridSearch(cost)
    search.run(0)
    assert search.queue == "heap"
    assert_same_costs(search.dist.reshape(cost.shape), mcp_cost_to_go(cost, (0, 0), 8))


def test_a_search_stopped_at_the_goal_keeps_only_final_costs() -> None:
    cost = random_costs(6)
    full = cost_to_go(cost, (0, 0))
    stopped = cost_to_go(cost, (0, 0), (20, 30))
    assert stopped[20, 30] == full[20, 30]
    settled = np.isfinite(stopped)
    np.testing.assert_array_equal(stopped[settled], full[settled])
    assert np.all(settled[full < full[20, 30]])
    left = np.isfinite(full) & ~settled
    assert left.any() and full[left].min() >= stopped[settled].max()


@pytest.mark.parametrize("costs", ["narrow (buckets)", "wide (heap)"])
def test_a_search_stopped_at_a_band_returns_the_least_cost_over_the_band(costs: str) -> None:
    cost = random_costs(10, (80, 80))
    if costs.startswith("wide"):
        cost = np.where(np.isfinite(cost), 10.0 ** (cost / 10), cost)
    full = cost_to_go(cost, (40, 40))
    band = (25, 60, 30, 70)
    outside = np.ones(cost.shape, bool)
    outside[25:60, 30:70] = False
    search = GridSearch(cost)
    least = search.run(40 * 80 + 40, band=band, stop_at_band=True)
    assert search.queue == costs.split("(")[1][:-1]
    assert least == full[outside].min()
    dist = search.dist.reshape(cost.shape)
    left = np.isfinite(full) & np.isinf(dist)
    assert left.any() and full[left].min() >= dist[np.isfinite(dist)].max()


# --- real data: Dubai labels mapped to costs -----------------------------------------------


def dubai_costs(shared_data: Path, tile: int, part: int) -> np.ndarray:
    """(rows, cols) float64 cost per metre of a Dubai mask, classes mapped by DUBAI_COST."""
    legend = json.loads((shared_data / "dubai" / "legend.json").read_text())
    path = shared_data / "dubai" / f"tile_{tile}" / "masks" / f"image_part_{part:03d}.png"
    rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    cost = np.full(rgb.shape[:2], DUBAI_COST["Unlabeled"])
    for colour, name in legend["mask_rgb_to_class"].items():
        value = tuple(int(v) for v in colour.strip("()").split(","))
        cost[(rgb == value).all(axis=-1)] = DUBAI_COST[name]
    return cost


def drivable_corner_cells(cost: np.ndarray) -> tuple[tuple[int, int], tuple[int, int]]:
    """The drivable (road or land) cells nearest the top-left and bottom-right corners."""
    rows, cols = np.nonzero(cost <= DUBAI_COST["Land (unpaved)"])
    first = np.argmin(rows + cols)
    last = np.argmax(rows + cols)
    return (int(rows[first]), int(cols[first])), (int(rows[last]), int(cols[last]))


@pytest.mark.parametrize("connectivity", [8, 16])
@pytest.mark.parametrize("lethal", ["dear", "impassable"])
def test_real_dubai_cost_map_paths_equal_mcp_geometric(
    shared_data: Path, connectivity: int, lethal: str
) -> None:
    cost = dubai_costs(shared_data, 2, 1)  # 544×509 px, ~0.5 m
    if lethal == "impassable":
        cost[cost >= DUBAI_COST["Building"]] = np.inf
    start, goal = drivable_corner_cells(cost)
    reference = mcp_cost_to_go(cost, start, connectivity, 0.5)
    assert_same_costs(cost_to_go(cost, start, connectivity=connectivity, resolution=0.5), reference)
    path = least_cost_path(
        cost.astype(np.float32), start, goal, connectivity=connectivity, resolution=0.5
    )
    assert_valid_path(cost, path.cells, start, goal, connectivity)
    assert path.cost == pytest.approx(reference[goal], rel=RTOL)


# --- conventions ---------------------------------------------------------------------------


def test_knight_moves_see_only_their_end_cells() -> None:
    cost = np.array([[1.0, np.inf, 1.0], [1.0, np.inf, 1.0]])
    path = least_cost_path(cost, (0, 0), (1, 2), connectivity=16, resolution=2.0)
    np.testing.assert_array_equal(path.cells, [[0, 0], [1, 2]])
    assert path.cost == pytest.approx(2.0 * math.sqrt(5))
    with pytest.raises(NoPath):
        least_cost_path(cost, (0, 0), (1, 2), connectivity=8)


def test_zero_nan_and_blocked_cells_are_impassable_like_inf() -> None:
    cost = random_costs(7)
    rng = np.random.default_rng(7)
    kinds = rng.integers(0, 4, cost.shape)
    shortcut = (rng.random(cost.shape) < 0.2) & np.isfinite(cost) & (cost > 0)
    shortcut[0, 0] = shortcut[-1, -1] = False
    as_inf = np.where(shortcut, np.inf, cost)
    marked = cost.copy()
    marked[shortcut & (kinds == 0)] = 0.0
    marked[shortcut & (kinds == 1)] = np.nan
    marked[shortcut & (kinds == 2)] = -np.inf
    blocked = shortcut & (kinds == 3)
    reference = mcp_cost_to_go(as_inf, (0, 0), 8)
    assert_same_costs(cost_to_go(marked, (0, 0), blocked=blocked), reference)


# --- crops ---------------------------------------------------------------------------------


@pytest.mark.parametrize("connectivity", [8, 16])
def test_plan_leg_on_crops_equals_planning_on_the_whole_grid(connectivity: int) -> None:
    rng = np.random.default_rng(8)
    cost = random_costs(8, (120, 150))
    passable = np.argwhere(np.isfinite(cost) & (cost > 0))
    for _ in range(6):
        start, goal = (tuple(int(v) for v in passable[i]) for i in rng.choice(len(passable), 2))
        margin = int(rng.integers(0, 10))
        try:
            whole = least_cost_path(cost, start, goal, connectivity=connectivity)
        except NoPath:
            with pytest.raises(NoPath):
                plan_leg(cost, start, goal, margin, connectivity=connectivity)
            continue
        leg = plan_leg(cost, start, goal, margin, connectivity=connectivity)
        assert leg.path.cost == pytest.approx(whole.cost, rel=RTOL)
        assert_valid_path(cost, leg.path.cells, start, goal, connectivity)


def test_plan_leg_finds_a_cheaper_road_outside_a_crop_its_first_path_never_touches() -> None:
    cost = np.full((60, 100), 50.0)
    cost[2, :] = 1.0  # a road along row 2, far outside the first crop (rows 25-35)
    start, goal = (30, 10), (30, 90)
    leg = plan_leg(cost, start, goal, 5)
    whole = least_cost_path(cost, start, goal)
    assert leg.path.cost == pytest.approx(whole.cost, rel=RTOL)
    assert leg.path.cost < 80 * 50.0  # not the straight line, which avoids the crop edge
    assert leg.attempts > 1 and leg.path.cells[:, 0].min() == 2


def test_plan_leg_reads_crops_through_a_reader_and_stops_growing_when_proven() -> None:
    cost = np.full((400, 400), 32.0)
    calls: list[Crop] = []

    def reader(row0: int, col0: int, rows: int, cols: int) -> np.ndarray:
        calls.append(Crop(row0, col0, rows, cols))
        return cost[row0 : row0 + rows, col0 : col0 + cols]

    leg = plan_leg(reader, (200, 200), (210, 220), 4, shape=cost.shape)
    assert leg.path.cost == pytest.approx(least_cost_path(cost, (200, 200), (210, 220)).cost)
    assert calls[-1] == leg.crop and len(calls) == leg.attempts
    assert leg.crop.rows * leg.crop.cols < cost.size / 4


def test_plan_leg_proves_an_enclosed_goal_unreachable_without_the_whole_grid() -> None:
    cost = np.full((300, 300), 10.0)
    cost[100:111, 100:111] = np.inf
    cost[103:108, 103:108] = 10.0  # a pocket inside a 3-cell-thick wall
    crops: list[Crop] = []

    def reader(row0: int, col0: int, rows: int, cols: int) -> np.ndarray:
        crops.append(Crop(row0, col0, rows, cols))
        return cost[row0 : row0 + rows, col0 : col0 + cols]

    with pytest.raises(NoPath):
        plan_leg(reader, (50, 50), (105, 105), 2, shape=cost.shape)
    assert max(c.rows * c.cols for c in crops) < cost.size


# --- bad inputs ----------------------------------------------------------------------------


def test_bad_endpoints_raise_invalid_endpoint_a_value_error() -> None:
    cost = random_costs(9)
    wall = tuple(int(v) for v in np.argwhere(~np.isfinite(cost))[0])
    for start, goal in [((-1, 0), (5, 5)), ((0, 0), (60, 0)), ((0, 0), wall)]:
        with pytest.raises(InvalidEndpoint, match=r"outside|impassable"):
            least_cost_path(cost, start, goal)
        with pytest.raises(ValueError):
            plan_leg(cost, start, goal, 3)
    with pytest.raises(InvalidEndpoint, match="blocked"):
        cost_to_go(cost, (0, 0), blocked=np.ones(cost.shape, bool))


def test_an_unreachable_goal_raises_no_path() -> None:
    cost = np.ones((20, 20))
    cost[:, 10] = np.inf
    with pytest.raises(NoPath, match="cannot be reached"):
        least_cost_path(cost, (0, 0), (19, 19))
    assert not np.isfinite(cost_to_go(cost, (0, 0))[:, 11:]).any()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"connectivity": 4}, "connectivity"),
        ({"resolution": 0.0}, "resolution"),
        ({"resolution": np.nan}, "resolution"),
        ({"blocked": np.zeros((3, 3), bool)}, "blocked"),
    ],
)
def test_bad_parameters_raise_value_error(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        cost_to_go(np.ones((5, 5)), (0, 0), **kwargs)


def test_bad_cost_arrays_and_readers_raise_value_error() -> None:
    for cost in (np.ones((2, 3, 4)), np.ones((0, 4)), np.ones((3, 3), complex)):
        with pytest.raises(ValueError, match="cost"):
            cost_to_go(cost, (0, 0))
    with pytest.raises(ValueError, match="shape"):
        plan_leg(lambda r, c, h, w: np.ones((h, w)), (0, 0), (1, 1), 2)
    with pytest.raises(ValueError, match="returned shape"):
        plan_leg(lambda r, c, h, w: np.ones((2, 2)), (0, 0), (5, 5), 2, shape=(10, 10))
    with pytest.raises(ValueError, match="margin"):
        plan_leg(np.ones((5, 5)), (0, 0), (1, 1), -1)
