"""A no-progress intervention says what the vehicle's map got wrong on the true best way."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio.transform

from mollsvc.costs import COST_MAX
from mollsvc.planning import least_cost_path, path_cost
from mollsvc.sim.drive import DriveParams, drive, true_weight
from mollsvc.sim.explain import OVERPRICED, explain_no_progress
from mollsvc.sim.perception import Perception
from mollsvc.sim.planner import PlanningMap, PriorPatch
from mollsvc.sim.table1 import no_progress_cause, no_progress_causes
from mollsvc.sim.world import world_from_classes
from tiles.grid import GridSpec

PERFECT = Perception(noise_at_0=0.0, noise_per_m=0.0, misclass_at_0=0.0, misclass_per_m=0.0)


@pytest.fixture
def walled():
    """60 × 60 cells of 2.5 m ground, a wall of buildings along row 30 open at its western
    end and through a gap one cell wide at column 30; start south of the gap, goal north."""
    grid = GridSpec("EPSG:2154", rasterio.transform.from_origin(0.0, 150.0, 2.5, 2.5), 60, 60)
    classes = np.zeros((60, 60), np.int16)
    classes[30, 2:] = 1
    classes[30, 30] = 0
    world = world_from_classes(grid, classes, ["ground", "building"])
    return world, classes


class WallPrior:
    """A mission that believes, sure of it, the gap is part of the wall: μ = ln 65535 on
    the wall and the gap, the truth elsewhere, σ_p 0.1, confident everywhere."""

    def __init__(self, world, classes):
        self.mu = np.log(world.cost).astype(np.float32)
        self.mu[30, 2:] = math.log(COST_MAX)

    def push(self, batch_id, rows, vehicle):
        pass

    def prior(self, x, y, radius_m, step=1):
        sigma = np.full(self.mu.shape, 0.1, np.float32)
        return PriorPatch(0, 0, self.mu, sigma, np.ones(self.mu.shape, bool))


def test_the_explanation_prices_both_ways_on_both_maps_and_names_the_wrong_cells(walled):
    world, classes = walled
    pmap = PlanningMap(world.grid, 1, prior_cap=30000.0)
    pmap.set_prior(WallPrior(world, classes).prior(0, 0, 0))
    truth = true_weight(world, pmap)
    here, goal = (45, 30), (15, 30)
    why = explain_no_progress(pmap, truth, here, goal)
    straight = least_cost_path(truth, here, goal, resolution=2.5).cells
    assert why["true_way_m"] == pytest.approx(75.0)
    assert why["true_way_cost"] == pytest.approx(path_cost(truth, straight, 2.5))
    believed = pmap.plan_cost()
    assert why["true_way_believed_cost"] == pytest.approx(path_cost(believed, straight, 2.5))
    # the map's own plan goes round the western end of the wall: longer, and on the map
    # cheaper than the true way through the predicted wall
    assert why["own_plan_m"] > 2 * 28 * 2.5
    assert why["own_plan_believed_cost"] < why["true_way_believed_cost"]
    assert why["own_plan_cost"] > why["true_way_cost"]
    # the one overpriced cell is the gap, the prediction's; the own plan is priced right
    assert why["overpriced_cells"] == 1 and len(why["worst"]) == 1
    assert why["underpriced_cells"] == 0 and why["worst_underpriced"] == []
    assert why["overpriced_by_source"] == {"told": 0, "perceived": 0, "prior": 1, "default": 0}
    gap = pmap.centre(np.array([[30, 30]]))[0]
    worst = why["worst"][0]
    assert worst["at"] == pytest.approx(gap) and worst["source"] == "prior"
    assert worst["along_m"] == pytest.approx(15 * 2.5)
    assert worst["believed"] == pytest.approx(30000.0) and worst["true"] == world.cost[30, 30]
    assert worst["believed"] > OVERPRICED * worst["true"]
    # a lethal misread of the gap blocks it: the true way costs inf on the map
    rows, cols = np.array([30]), np.array([30])
    pmap.add_perception(rows, cols, np.array([COST_MAX]), np.array([10.0]))
    why = explain_no_progress(pmap, truth, here, goal)
    assert why["true_way_believed_cost"] is None
    assert why["worst"][0]["believed"] is None and why["worst"][0]["source"] == "perceived"
    assert why["overpriced_by_source"]["perceived"] == 1
    # no way on the true map: said so
    closed = true_weight(world, pmap)
    closed[30, :] = np.inf
    assert explain_no_progress(pmap, closed, here, goal) == {"true_way": None}


def test_a_drive_made_to_detour_by_a_wrong_prior_reports_why_at_each_intervention(walled):
    """MOLL driving with a prior sure the gap is wall goes round the wall's western end, a
    detour the true map does not make worth it: after `stuck_s` without progress it is
    put back, and every intervention names the gap and the prior."""
    world, classes = walled
    pmap = PlanningMap(world.grid, 1)
    start, goal = pmap.centre(np.array([[45, 30], [15, 30]]))
    params = DriveParams(stuck_s=10.0, max_time_s=60.0, far_radius_m=0.0)
    client = WallPrior(world, classes)
    result = drive(world, start, goal, "moll", client=client, perception=PERFECT, params=params)
    assert result.stuck_events >= 1
    gap = pmap.centre(np.array([[30, 30]]))[0]
    for event in result.events:
        why = event["explained"]
        assert why["overpriced_by_source"]["prior"] >= 1
        assert why["worst"][0]["at"] == pytest.approx(gap)
        assert why["worst"][0]["source"] == "prior"
        assert len(why["worst"]) == why["overpriced_cells"]
    # perception alone drives straight through the gap: no intervention, nothing to explain
    alone = drive(world, start, goal, "perception", perception=PERFECT, params=params)
    assert alone.finished and alone.events == []
    assert no_progress_causes([result, alone]) == {"overpriced-prior": result.stuck_events}


def test_a_plan_into_a_dead_end_is_explained_by_the_default_cost_underpricing_it(walled):
    """The wall closed at the gap, the map knowing nothing: the true way goes round the
    wall's western end, the vehicle's own plan straight through the unseen wall, which the
    default cost (48 per metre) prices far below its truth (lethal). Nothing on the true
    way is overpriced (ground: 32 per metre, under twice the default), so the cause is the
    own plan's underpriced cell: the wall, by default."""
    world, classes = walled
    classes = classes.copy()
    classes[30, 30] = 1
    world = world_from_classes(world.grid, classes, ["ground", "building"])
    pmap = PlanningMap(world.grid, 1)
    truth = true_weight(world, pmap)
    here, goal = (45, 30), (15, 30)
    why = explain_no_progress(pmap, truth, here, goal)
    assert why["own_plan_m"] == pytest.approx(75.0)
    assert why["own_plan_cost"] is None  # through a lethal cell
    assert why["own_plan_believed_cost"] == pytest.approx(75.0 * 48.0)
    assert why["true_way_believed_cost"] > why["own_plan_believed_cost"]
    assert why["overpriced_cells"] == 0 and why["worst"] == []
    # the own plan crosses the wall in one cell; all its other cells are ground at 48 > 32
    assert why["underpriced_cells"] == 1
    assert why["underpriced_by_source"] == {"told": 0, "perceived": 0, "prior": 0, "default": 1}
    (cell,) = why["worst_underpriced"]
    assert cell["at"] == pytest.approx(pmap.centre(np.array([[30, 30]]))[0])
    assert cell["along_m"] == pytest.approx(15 * 2.5)
    assert cell["believed"] == pytest.approx(48.0) and cell["true"] is None
    assert cell["source"] == "default"
    assert no_progress_cause(why) == "underpriced-default"
    # read one cell of the wall, the plan crosses the next; read all, it goes round as
    # the true way does: nothing left to explain
    pmap.add_perception(np.array([30]), np.array([30]), np.array([COST_MAX]), np.array([1.0]))
    assert no_progress_cause(explain_no_progress(pmap, truth, here, goal)) == "underpriced-default"
    wall = np.arange(2, 60)
    pmap.add_perception(
        np.full(wall.size, 30), wall, np.full(wall.size, COST_MAX), np.ones(wall.size)
    )
    why = explain_no_progress(pmap, truth, here, goal)
    assert why["own_plan_cost"] == pytest.approx(why["true_way_cost"])
    assert no_progress_cause(why) == "none"
