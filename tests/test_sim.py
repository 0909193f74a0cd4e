"""Simulator invariants on the real labelled sample scene (and a real LiDAR suburb):
determinism, perception noise statistics, interventions, and the oracle driving the
planner's optimum."""

from __future__ import annotations

import numpy as np
import pytest

from mollsvc.planning import cost_to_go, least_cost_path, path_cost
from mollsvc.service.missions import MissionService
from mollsvc.service.scenes import register_sample_scene
from mollsvc.sim.courses import DRIVABLE_MAX_COST, Course, draw_courses
from mollsvc.sim.drive import DriveParams, RunResult, drive
from mollsvc.sim.perception import Perception, Sensor
from mollsvc.sim.planner import PlanningMap, PriorPatch, block_max, plan_weight
from mollsvc.sim.table1 import format_table, summary
from mollsvc.sim.transport import InProcessClient
from mollsvc.sim.world import LETHAL_COST, load_classes, sample_world
from tests.api_helpers import truth_cost

PERFECT = Perception(noise_at_0=0.0, noise_per_m=0.0, misclass_at_0=0.0, misclass_per_m=0.0)


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory):
    service = MissionService.open(tmp_path_factory.mktemp("sim"), cache_bytes=64 << 20)
    scene = register_sample_scene(service.scenes)
    world = sample_world(service.scenes.open(scene).grid)
    return service, scene, world


@pytest.fixture(scope="module")
def course(setup):
    _, _, world = setup
    return draw_courses(world, 1, seed=2, min_distance_m=120.0)[0]


def test_world_costs_are_the_class_table_on_the_real_mask(setup):
    _, _, world = setup
    np.testing.assert_array_equal(world.cost, truth_cost().astype(np.float32))


def test_courses_are_reproducible_drivable_and_far_apart(setup):
    _, _, world = setup
    a = draw_courses(world, 5, seed=7, min_distance_m=200.0)
    b = draw_courses(world, 5, seed=7, min_distance_m=200.0)
    assert a == b and a != draw_courses(world, 5, seed=8, min_distance_m=200.0)
    for c in a:
        assert c.length_m >= 200.0
        assert world.cost_at(*c.start) <= DRIVABLE_MAX_COST
        assert world.cost_at(*c.goal) <= DRIVABLE_MAX_COST


def test_perception_noise_and_misclassification_match_their_parameters(setup):
    _, _, world = setup
    x, y = draw_courses(world, 1, seed=1)[0].start
    rng = np.random.default_rng(0)
    noisy = Perception(noise_at_0=0.1, noise_per_m=0.01, misclass_at_0=0.0, misclass_per_m=0.0)
    rows = np.concatenate([Sensor(world, noisy).sense(x, y, rng) for _ in range(40)])
    true = np.array([world.cost_at(a, b) for a, b in rows[:, :2]])
    # cells whose true cost is ≥ 3σ from both clipping bounds (16 and lethal)
    room = 3 * noisy.sigma(rows[:, 3])
    inside = (np.log(true / 16) > room) & (np.log(LETHAL_COST / true) > room)
    log_ratio = np.log(rows[inside, 2] / true[inside])
    r = rows[inside, 3]
    for lo, hi in [(0, 5), (5, 10), (10, 15)]:
        sel = (r >= lo) & (r < hi)
        expected = noisy.sigma(r[sel])
        assert abs(log_ratio[sel].mean()) < 0.02
        assert log_ratio[sel].std() == pytest.approx(np.sqrt(np.mean(expected**2)), rel=0.05)
    wrong = Perception(noise_at_0=0.0, noise_per_m=0.0, misclass_at_0=0.05, misclass_per_m=0.02)
    rows = np.concatenate([Sensor(world, wrong).sense(x, y, rng) for _ in range(40)])
    true = np.array([world.cost_at(a, b) for a, b in rows[:, :2]])
    classes = np.asarray(world.class_costs)
    p_differs = 1 - np.mean(np.isclose(classes[:, None], classes[None, :]), axis=0).mean()
    for lo, hi in [(0, 5), (10, 15)]:
        sel = (rows[:, 3] >= lo) & (rows[:, 3] < hi)
        expected = (wrong.misclass(rows[sel, 3]) * p_differs).mean()
        assert np.mean(rows[sel, 2] != true[sel]) == pytest.approx(expected, rel=0.15)
    assert rows[:, 3].max() <= wrong.range_m


def test_runs_are_deterministic_for_a_seed(setup, course):
    _, _, world = setup
    a = drive(world, course.start, course.goal, "perception", seed=4)
    b = drive(world, course.start, course.goal, "perception", seed=4)
    assert a.finished and a.to_dict() == b.to_dict()
    np.testing.assert_array_equal(a.track, b.track)


def test_the_vehicle_is_never_in_a_lethal_cell_without_an_intervention(setup):
    _, _, world = setup

    def crosses_lethal(c) -> bool:
        t = np.linspace(0, 1, 500)[:, None]
        line = np.array(c.start) * (1 - t) + np.array(c.goal) * t
        return any(world.cost_at(x, y) >= LETHAL_COST for x, y in line)

    course = next(c for c in draw_courses(world, 10, seed=3) if crosses_lethal(c))
    seen: list[float] = []
    blind = Perception(range_m=0.01, noise_at_0=0.0, noise_per_m=0.0, misclass_at_0=0.0)
    result = drive(
        world,
        course.start,
        course.goal,
        "perception",
        perception=blind,
        params=DriveParams(max_time_s=240.0),
        on_tick=lambda t, pos: seen.append(world.cost_at(*pos)),
    )
    assert result.lethal_entries > 0  # blind, it does run into buildings …
    assert max(seen) < LETHAL_COST  # … and every time it is put back and counted
    assert result.interventions == result.lethal_entries + result.stuck_events
    # each is reported where it happened and where the operator put the vehicle
    events = result.to_dict()["events"]
    assert len(events) == result.interventions
    lethal = [e for e in events if e["kind"] == "lethal"]
    assert len(lethal) == result.lethal_entries
    assert all(world.cost_at(*e["at"]) >= LETHAL_COST > world.cost_at(*e["to"]) for e in lethal)
    times = [e["t_s"] for e in events]
    assert times == sorted(times) and times[-1] <= result.time_s


def test_with_a_perfect_prior_the_vehicle_drives_the_planners_optimum(setup, course):
    _, _, world = setup
    params = DriveParams(goal_radius_m=0.01)  # drive onto the goal itself
    result = drive(world, course.start, course.goal, "oracle", perception=PERFECT, params=params)
    assert result.finished and result.interventions == 0
    pmap = PlanningMap(world.grid, 2, params.default_cost)
    true_cost = block_max(world.cost, 2, LETHAL_COST)
    truth = plan_weight(true_cost, pmap.objective, pmap.blocked_above)
    truth[true_cost >= pmap.blocked_above] = np.inf
    start, goal = pmap.cell_of(*course.start), pmap.cell_of(*course.goal)
    optimum = least_cost_path(truth, start, goal, resolution=pmap.resolution).cost
    cells = result.visited
    assert tuple(cells[0]) == start and tuple(cells[-1]) == goal
    steps = np.hypot(*np.diff(cells, axis=0).T) * pmap.resolution
    costs = truth[cells[:, 0], cells[:, 1]]
    driven = float(np.sum(steps * 0.5 * (costs[1:] + costs[:-1])))
    assert driven == pytest.approx(optimum, rel=1e-9)


def test_moll_learns_through_the_service_in_process(setup, course):
    service, scene, world = setup
    mission = service.create_mission(scene).id
    client = InProcessClient(service, mission)
    result = drive(
        world,
        course.start,
        course.goal,
        "moll",
        client=client,
        params=DriveParams(max_time_s=30.0),
    )
    record = service.mission(mission)
    assert record.n_batches == 150 or result.finished  # 30 s at 5 Hz
    assert record.stats.n > 1000 and record.version > 0
    assert len(service.missions.track(mission)) == record.n_batches


def test_one_misread_neither_clears_an_obstacle_seen_many_times_nor_blocks_open_ground(setup):
    _, _, world = setup
    pmap = PlanningMap(world.grid, 2)
    wall, ground = (10, 10), (10, 20)
    rows = np.array([20, 20, 21, 21, 20, 20, 21, 21])
    cols = np.array([20, 21, 20, 21, 40, 41, 40, 41])  # the scene cells of both blocks
    rng_m = np.full(8, 3.0)

    def read(wall_cost: float, ground_cost: float) -> None:
        cost = np.array([wall_cost] * 4 + [ground_cost] * 4)
        pmap.add_perception(rows, cols, cost, rng_m)

    for _ in range(10):
        read(LETHAL_COST, 48.0)
    read(16.0, LETHAL_COST)  # one misread of each, at the same range
    assert pmap.blocked[wall] and not pmap.blocked[ground]
    assert pmap.plan_cost()[ground] == 48.0
    for _ in range(10):  # … but consistent evidence does change the belief
        read(16.0, LETHAL_COST)
    assert not pmap.blocked[wall] and pmap.blocked[ground]


def _read_block(pmap: PlanningMap, block: tuple[int, int], cost: float) -> None:
    """One reading of every scene cell of a 2×2 planning block, at 3 m."""
    i, j = block
    rows, cols = np.array([2 * i, 2 * i, 2 * i + 1, 2 * i + 1]), np.array([2 * j, 2 * j + 1] * 2)
    pmap.add_perception(rows, cols, np.full(4, cost), np.full(4, 3.0))


def test_the_oracles_prior_outweighs_a_misread_gap_and_shortens_a_misread_block(setup):
    _, _, world = setup
    pmap = PlanningMap(world.grid, 2)
    pmap.set_prior_everywhere(world.cost)
    truth = block_max(world.cost, 2, LETHAL_COST)
    wall = tuple(np.argwhere(truth >= LETHAL_COST)[0])
    ground = tuple(np.argwhere(truth <= 48.0)[0])
    assert not pmap.blocked[wall]  # the prior alone never blocks a cell not seen
    _read_block(pmap, wall, 16.0)  # one misread of each, as the first reading
    _read_block(pmap, ground, LETHAL_COST)
    assert pmap.blocked[wall] and not np.isfinite(pmap.plan_cost()[wall])
    assert pmap.blocked[ground]  # one lethal reading blocks, whatever the prior …
    _read_block(pmap, ground, 48.0)
    assert not pmap.blocked[ground]  # … but one passable reading clears it (readings alone: 3)
    assert pmap.prior_clamp == 5.0
    for _ in range(3):  # 4 passable readings in all: 5 − 4 > 0, still a wall
        _read_block(pmap, wall, 16.0)
    assert pmap.blocked[wall]
    _read_block(pmap, wall, 16.0)  # the 5th: the readings overturn the prior
    assert not pmap.blocked[wall]
    # what the operator says takes the readings alone, however sure the prior
    pmap.mark_lethal(*pmap.centre(np.array([ground]))[0])
    for _ in range(9):  # 10 − 9 > 0; with the prior's −2 it would be open
        _read_block(pmap, ground, 48.0)
    assert pmap.blocked[ground]


def test_a_confident_prediction_takes_its_log_odds_in_readings_to_overturn(setup):
    _, _, world = setup
    pmap = PlanningMap(world.grid, 2)
    # 2×2 blocks of one prediction: ln cost μ with σ_p 1, so P_L = 1 − Φ(ln 30000 − μ)
    from scipy.stats import norm

    mu = np.full((4, 4), np.log(30000.0) + 2.0, np.float32)
    mu[:, 2:] = np.log(30000.0) - 0.7
    pmap.set_prior(PriorPatch(0, 0, mu, np.ones((4, 4), np.float32), np.ones((4, 4), bool)))
    sure_wall, likely_ground = (0, 0), (0, 1)
    odds = np.log(norm.cdf([2.0, -0.7]) / norm.sf([2.0, -0.7]))  # 3.76 and −1.14 nats
    np.testing.assert_allclose(pmap.prior_odds[:2, :2], [odds, odds], rtol=1e-5)
    passable_reads = 0
    while pmap.blocked[sure_wall] or passable_reads == 0:
        _read_block(pmap, sure_wall, 48.0)
        passable_reads += 1
    assert passable_reads == int(np.floor(odds[0] / pmap.lethal_miss)) + 1  # 4
    assert pmap.plan_cost()[sure_wall] == 48.0  # then the reading is the cost
    _read_block(pmap, likely_ground, LETHAL_COST)  # 3 − 1.14 > 0
    assert pmap.blocked[likely_ground]
    _read_block(pmap, likely_ground, 16.0)  # 2 − 1.14 > 0
    assert pmap.blocked[likely_ground]
    _read_block(pmap, likely_ground, 16.0)  # 1 − 1.14 < 0
    assert not pmap.blocked[likely_ground]
    # the prior's floor: sure of open ground, it still speaks for less than a lethal reading
    sure = np.full((2, 2), np.log(16.0), np.float32)
    pmap.set_prior(PriorPatch(0, 0, sure, np.ones((2, 2), np.float32), np.ones((2, 2), bool)))
    assert pmap.prior_odds[0, 0] == -(pmap.lethal_hit - pmap.lethal_miss)
    with pytest.raises(ValueError, match="prior_clamp"):  # readings could not overturn it
        PlanningMap(world.grid, 2, prior_clamp=pmap.lethal_clamp)
    with pytest.raises(ValueError, match="lethal_miss"):  # no floor below one lethal reading
        PlanningMap(world.grid, 2, lethal_miss=pmap.lethal_hit)


def test_a_cell_one_lethal_reading_speaks_for_weighs_as_a_predicted_obstacle_to_recheck(setup):
    _, _, world = setup
    usual = PlanningMap(world.grid, 2, prior_cap=1000.0)
    recheck = PlanningMap(world.grid, 2, prior_cap=1000.0, recheck_odds=3.0)
    block = (5, 5)
    for pmap in (usual, recheck):
        _read_block(pmap, block, 48.0)
        _read_block(pmap, block, LETHAL_COST)  # −1 + 3 = 2 nats
    assert usual.blocked[block] and not np.isfinite(usual.plan_cost()[block])
    assert not recheck.blocked[block]
    assert recheck.plan_cost()[block] == 1000.0  # a prediction of impassable, capped
    _read_block(recheck, block, 48.0)  # 1 nat: still in doubt
    assert recheck.plan_cost()[block] == 1000.0
    _read_block(recheck, block, 48.0)  # 0: the passable reading is the cost again
    assert recheck.plan_cost()[block] == 48.0
    _read_block(recheck, block, LETHAL_COST)
    _read_block(recheck, block, LETHAL_COST)  # 6 nats: two readings block
    assert recheck.blocked[block] and recheck.blocked_at(np.array([5 * recheck.shape[1] + 5]))[0]
    with pytest.raises(ValueError, match="recheck_odds"):
        PlanningMap(world.grid, 2, recheck_odds=-1.0)


def test_the_prior_weighs_as_its_expected_weight_with_the_chance_of_a_lethal_cell(setup):
    _, _, world = setup
    pmap = PlanningMap(world.grid, 1)
    mu = np.log(np.array([[48.0, 48.0], [20000.0, 20000.0]], np.float32))
    sigma = np.array([[0.5, 0.5], [0.5, 2.0]], np.float32)
    pmap.set_prior(PriorPatch(0, 0, mu, sigma, np.ones((2, 2), bool)))
    from scipy.stats import norm

    p = norm.sf(np.log(pmap.blocked_above), mu.astype(np.float64), sigma.astype(np.float64))
    passable = np.exp(mu.astype(np.float64))
    expected = (1 - p) * passable + p * LETHAL_COST
    np.testing.assert_allclose(pmap.plan_cost()[:2, :2], expected, rtol=1e-6)
    assert pmap.plan_cost()[1, 1] > pmap.plan_cost()[1, 0]  # less sure, more likely lethal


def test_a_prior_cap_bounds_what_a_prediction_weighs(setup):
    _, _, world = setup
    pmap = PlanningMap(world.grid, 1, prior_cap=1000.0)
    mu = np.log(np.array([[48.0, 5000.0], [20000.0, 60000.0]], np.float32))
    sigma = np.full((2, 2), 0.5, np.float32)
    pmap.set_prior(PriorPatch(0, 0, mu, sigma, np.ones((2, 2), bool)))
    from scipy.stats import norm

    p = norm.sf(np.log(pmap.blocked_above), mu.astype(np.float64), sigma.astype(np.float64))
    expected = (1 - p) * np.minimum(np.exp(mu.astype(np.float64)), 1000.0) + p * 1000.0
    np.testing.assert_allclose(pmap.plan_cost()[:2, :2], expected, rtol=1e-6)


def test_by_default_a_predicted_obstacle_never_weighs_less_than_trees_seen_passable(setup):
    # a wall (seen) between start and goal with two gaps: trees read passable (10 000) on
    # the straight line, and 6 cells aside a cell not seen yet that the prior is sure is a
    # wall; the default planner crosses the trees, a cap below their cost tests the wall
    _, _, world = setup
    start, goal, trees, predicted = (50, 30), (50, 70), (50, 50), (56, 50)
    default = DriveParams().prior_cap
    plans = {}
    for cap in (default, 1000.0):
        pmap = PlanningMap(world.grid, 2, prior_cap=cap)
        pmap.lethal_odds[:, 50] = pmap.lethal_clamp
        pmap.seen[:, 50] = True
        pmap.lethal_odds[trees], pmap.perceived[trees] = -pmap.lethal_miss, 10000.0
        pmap.lethal_odds[predicted], pmap.seen[predicted] = 0.0, False
        wall = np.full((2, 2), np.log(LETHAL_COST), np.float32)
        pmap.set_prior(
            PriorPatch(
                2 * 56, 2 * 50, wall, np.full((2, 2), 0.3, np.float32), np.ones((2, 2), bool)
            )
        )
        assert pmap.plan_cost()[predicted] == pytest.approx(cap, rel=1e-6)  # P_L ≈ 1
        plans[cap] = {tuple(c) for c in pmap.plan(start, goal)}
    assert default == pmap.blocked_above  # the costliest passable reading
    assert trees in plans[default] and predicted not in plans[default]
    assert predicted in plans[1000.0] and trees not in plans[1000.0]


def test_path_cost_is_the_planners_own_count_and_a_near_equal_plan_keeps_the_path(setup):
    from mollsvc.sim.drive import _keep

    _, _, world = setup
    pmap = PlanningMap(world.grid, 2)
    rng = np.random.default_rng(3)
    pmap.perceived[:] = rng.uniform(16, 200, pmap.shape).astype(np.float32)
    start, goal = (40, 40), (40, 100)
    best = least_cost_path(pmap.plan_cost(), start, goal, resolution=pmap.resolution)
    assert path_cost(pmap.plan_cost(), best.cells, pmap.resolution) == pytest.approx(
        best.cost, rel=1e-9
    )
    # a path followed now: a detour north of the best one, through cell centres
    detour = np.array([(40 - min(c - 40, 100 - c, 6), c) for c in range(40, 101)], np.int64)
    extra = path_cost(pmap.plan_cost(), detour, pmap.resolution) / best.cost - 1
    assert 0 < extra < 1
    following = np.vstack([pmap.centre(detour[1:-1]), pmap.centre(detour[-1:])])
    assert _keep(pmap, following, start, best.cells, False, extra * 1.01)
    assert not _keep(pmap, following, start, best.cells, False, extra * 0.99)
    assert not _keep(pmap, following, start, best.cells, True, 10.0)  # blocked ahead
    assert not _keep(pmap, following, start, best.cells, False, 0.0)  # no hysteresis


def test_a_vehicle_crawling_through_large_cells_is_not_held_back_by_re_plans():
    # trees on 2.5 m cells (the LiDAR scenes' grid): at 0.3 m/s the vehicle needs 4 s to
    # leave a cell's centre, and the map changes as it perceives, so it re-plans every
    # 2 s; a re-plan that started from its own cell's centre sent it back each time (a
    # LiDAR suburb course never reached a goal 2.15 m away, a prior pulled every 2 s)
    import rasterio.transform

    from mollsvc.costs import speed_mps
    from mollsvc.sim.drive import waypoints
    from mollsvc.sim.world import world_from_classes
    from tiles.grid import GridSpec

    grid = GridSpec("EPSG:2154", rasterio.transform.from_origin(0.0, 100.0, 2.5, 2.5), 40, 40)
    world = world_from_classes(grid, np.zeros((40, 40), np.int16), ["tree canopy"])
    pmap = PlanningMap(world.grid, 1)
    start, goal = pmap.centre(np.array([[20, 20]]))[0], pmap.centre(np.array([[20, 26]]))[0]
    params = DriveParams(max_time_s=200.0)
    result = drive(world, start, goal, "perception", perception=PERFECT, params=params)
    crawl = (15.0 - params.goal_radius_m) / float(speed_mps(np.array(10000.0)))  # 6 cells
    assert result.finished and result.interventions == 0
    assert result.time_s == pytest.approx(crawl, abs=1.0)
    # off-centre, an edge neighbour is driven to straight, a diagonal one via the centre
    ahead = pmap.centre(np.array([[21, 20], [22, 21]]))
    straight = waypoints(pmap, np.array([[20, 20], [21, 20], [22, 21]]), ahead[-1])
    np.testing.assert_array_equal(straight, ahead)
    diagonal = waypoints(pmap, np.array([[20, 20], [21, 21]]), ahead[-1])
    np.testing.assert_array_equal(diagonal, np.vstack([start, ahead[-1]]))


def test_one_mission_driven_over_several_runs_learns_every_runs_batches(setup, course):
    service, scene, world = setup
    mission = service.create_mission(scene).id
    client = InProcessClient(service, mission)
    params = DriveParams(max_time_s=10.0)
    runs = [
        drive(world, course.start, course.goal, "moll", client=client, params=params, seed=s)
        for s in (0, 1)
    ]
    record = service.mission(mission)
    assert not any(r.finished for r in runs)
    assert record.n_batches == 2 * 50  # 10 s at 5 Hz, twice: none taken for a retry


def test_a_detour_the_true_map_makes_worth_it_is_progress(shared_data):
    """On a real LiDAR suburb (IGN LiDAR HD, 2.5 m classes) the cheapest way to the goal
    skirts houses and gardens for minutes, getting no closer as the crow walks through the
    trees; with a perfect map and perception the vehicle drives it without an
    intervention — progress is the true least cost to go, not distance."""
    import rasterio

    from mollsvc.sim.world import read_legend, world_from_classes
    from tiles.grid import GridSpec

    labels = shared_data / "ign_lidarhd" / "derived_0382_6565_cls_2p5m.tif"
    with rasterio.open(labels) as ds:
        grid = GridSpec(ds.crs, ds.transform, ds.width, ds.height)
    classes, names = load_classes(labels, read_legend(shared_data / "ign_lidarhd" / "classes.json"))
    world = world_from_classes(grid, classes, names)
    course = draw_courses(world, 1, seed=0, min_distance_m=400.0)[0]
    params = DriveParams()
    result = drive(world, course.start, course.goal, "oracle", perception=PERFECT, params=params)
    assert result.finished and result.interventions == 0
    # distance to the goal through passable cells, as the crow walks (trees included)
    pmap = PlanningMap(world.grid, 1)
    passable = world.cost < LETHAL_COST
    unit = np.where(passable, 1.0, np.inf)
    goal = pmap.cell_of(*course.goal)
    crow = cost_to_go(unit, goal, resolution=world.grid.resolution)
    r, c = world.grid.xy_to_rowcol(result.track[:, 0], result.track[:, 1])
    along = crow[r, c]
    best, since, longest = np.inf, 0, 0
    for i, d in enumerate(along):
        if d < best - 1.0:
            best, since = d, i
        longest = max(longest, i - since)
    assert longest / params.tick_hz > params.stuck_s  # distance would have counted it stuck


def test_a_far_patch_is_pulled_before_the_near_one_and_reaches_the_planning_map(setup, course):
    service, scene, world = setup
    pulls: list[tuple[float, PriorPatch]] = []

    class Recording(InProcessClient):
        def prior(self, x, y, radius_m, step=1):
            patch = super().prior(x, y, radius_m, step)
            pulls.append((radius_m, patch))
            return patch

    params = DriveParams(max_time_s=30.0, far_radius_m=200.0, far_resolution_m=2.0)
    client = Recording(service, service.create_mission(scene).id)
    drive(world, course.start, course.goal, "moll", client=client, params=params)
    # every 10 s a far pull (4 × 0.5 m cells a pixel) just before a near one (every 2 s)
    assert [(r, p.step) for r, p in pulls[:3]] == [(200.0, 4), (75.0, 1), (75.0, 1)]
    assert [i for i, (r, _) in enumerate(pulls) if r == 200.0] == [0, 6, 12]
    far = pulls[12][1]
    assert far.mu.shape[0] * 4 * 0.5 >= 400.0  # it reaches 200 m each way
    # on a planning map (1 m cells), a confident far pixel weighs as its expected weight on
    # each of the 2 × 2 planning cells it covers (closed form, as for a full patch)
    pmap = PlanningMap(world.grid, 2)
    pmap.set_prior(far)
    inside = np.argwhere(far.confident)
    inside = inside[(far.row0 + inside[:, 0] * 4 >= 0) & (far.col0 + inside[:, 1] * 4 >= 0)]
    inside = inside[
        (far.row0 + inside[:, 0] * 4 + 4 <= world.grid.height)
        & (far.col0 + inside[:, 1] * 4 + 4 <= world.grid.width)
    ]
    assert len(inside) > 100
    from scipy.stats import norm

    mu = far.mu[inside[:, 0], inside[:, 1]].astype(np.float64)
    sd = far.sigma[inside[:, 0], inside[:, 1]].astype(np.float64)
    p = norm.sf(np.log(pmap.blocked_above), mu, sd)
    expected = (1 - p) * np.clip(np.exp(mu), 16.0, pmap.blocked_above) + p * LETHAL_COST
    i = (far.row0 + inside[:, 0] * 4) // 2
    j = (far.col0 + inside[:, 1] * 4) // 2
    cost = pmap.plan_cost()
    for di in (0, 1):
        for dj in (0, 1):
            np.testing.assert_allclose(cost[i + di, j + dj], expected, rtol=1e-5)


def test_the_far_patch_asks_only_for_what_reaches_the_scene_and_plans_the_same(setup, course):
    """A 1000 m far patch on the bundled scene (563 m × 529 m) is mostly off it; the vehicle
    asks for no more than reaches the scene's farthest edge, and its planning map is the
    same as with the whole square."""
    service, scene, world = setup
    client = InProcessClient(service, service.create_mission(scene).id)
    drive(
        world, course.start, course.goal, "moll", client=client, params=DriveParams(max_time_s=20.0)
    )
    params = DriveParams()
    left, bottom, right, top = world.grid.bounds
    x, y = (left + right) / 2, (top + bottom) / 2
    radius = params.far_radius(world.grid, x, y)
    assert max(right - left, top - bottom) / 2 < radius < 300.0 < params.far_radius_m
    assert params.far_radius(world.grid, left + 1.0, top - 1.0) < 600.0
    step = params.far_step(world.grid.resolution)
    maps = []
    for r in (radius, params.far_radius_m):
        pmap = PlanningMap(world.grid, 2)
        pmap.set_prior(client.prior(x, y, r, step))
        maps.append(pmap.prior)
    assert np.isfinite(maps[0]).any()  # confident somewhere, after 20 s of learning
    np.testing.assert_array_equal(maps[0], maps[1])


def test_a_misread_blocking_a_one_cell_gap_is_read_again_before_a_detour(monkeypatch):
    # a wall of buildings with a gap one 2.5 m cell wide on the straight way to the goal
    # and a detour round its end; perception is perfect but for one lethal misread of the
    # gap, the first time it comes into range (on the LiDAR suburb such a misread at the
    # edge of range sent the oracle itself on a detour of a kilometre)
    import rasterio.transform

    import mollsvc.sim.drive as drive_module
    from mollsvc.costs import COST_MAX
    from mollsvc.sim.world import world_from_classes
    from tiles.grid import GridSpec

    grid = GridSpec("EPSG:2154", rasterio.transform.from_origin(0.0, 150.0, 2.5, 2.5), 60, 60)
    classes = np.zeros((60, 60), np.int16)  # ground
    classes[30, 2:] = 1  # the wall, open round its western end …
    classes[30, 30] = 0  # … and through its gap
    world = world_from_classes(grid, classes, ["ground", "building"])
    gap = grid.rowcol_to_xy(np.array([30]), np.array([30]))
    misread = {"done": False, "again_after": None, "seen": 0}

    class MisreadOnce(Sensor):
        """Misreads the gap the first time it is in range (and, with `again_after` set, the
        tick that many ticks later)."""

        def sense(self, x, y, rng):
            rows = super().sense(x, y, rng)
            at_gap = (rows[:, 0] == gap[0][0]) & (rows[:, 1] == gap[1][0])
            if at_gap.any():
                again = misread["seen"] == misread["again_after"]
                if not misread["done"] or again:
                    rows[at_gap, 2], misread["done"] = COST_MAX, True
                misread["seen"] += 1
            return rows

    pmap = PlanningMap(world.grid, 1)
    start, goal = pmap.centre(np.array([[45, 30], [15, 30]]))
    straight = drive(world, start, goal, "perception", perception=PERFECT)
    monkeypatch.setattr(drive_module, "Sensor", MisreadOnce)
    runs = {}
    for reread_s in (1.0, 0.0):
        misread["done"] = False
        params = DriveParams(reread_s=reread_s)
        for mode in ("perception", "oracle"):
            runs[mode, reread_s] = drive(
                world, start, goal, mode, perception=PERFECT, params=params
            )
            assert misread["done"] and runs[mode, reread_s].finished
            misread["done"] = False
    along = 75.0 - DriveParams().goal_radius_m  # 30 cells north, to within the goal radius
    assert straight.rereads == 0 and straight.distance_m == pytest.approx(along, abs=1.0)
    for mode in ("perception", "oracle"):
        reread = runs[mode, 1.0]
        assert reread.rereads == 1 and reread.interventions == 0
        assert reread.distance_m == pytest.approx(straight.distance_m, abs=1e-6)
        # it drove on while it read the gap again (one passable reading lifts the oracle's
        # block, three perception's): no time lost
        assert reread.time_s == pytest.approx(straight.time_s)
        detoured = runs[mode, 0.0]
        # without: it turns for the end of the wall (here it stays in range, reads the gap
        # again and comes back: 2–4 m more; out of range it would not come back)
        assert detoured.rereads == 0 and detoured.distance_m > straight.distance_m + 1.0
    # a second misread, after the first was read again and lifted, is read again too
    # (perception alone: three passable readings lift the first; the second comes 1.2 s
    # after it, later than `reread_s` after the first block began)
    misread.update(done=False, seen=0, again_after=6)
    twice = drive(world, start, goal, "perception", perception=PERFECT)
    assert misread["seen"] > 6 and twice.rereads == 2
    assert twice.distance_m == pytest.approx(straight.distance_m, abs=1e-6)
    # a gap closed for real is confirmed by the next reading and driven round, never into
    classes[30, 30] = 1
    closed = world_from_classes(grid, classes, ["ground", "building"])
    for mode in ("perception", "oracle"):
        result = drive(closed, start, goal, mode, perception=PERFECT)
        assert result.finished and result.interventions == 0
        assert result.distance_m > 2 * 28 * 2.5  # round the western end of the wall


def test_table1_summary_gives_medians_totals_and_the_share_of_the_oracles_gain_in_each():
    """Medians and totals over courses, MOLL's share of the oracle's gain in each, and the
    courses MOLL drove faster than perception only, against the arithmetic by hand."""
    times = {  # per course: perception, moll, oracle (s); course 2 is a long one
        "perception": [100.0, 200.0, 900.0],
        "moll": [90.0, 210.0, 300.0],
        "oracle": [80.0, 150.0, 250.0],
    }
    empty = np.zeros((0, 2))
    results = {
        i: {
            m: RunResult(m, True, t[i], 2.0 * t[i], 0, track=empty, visited=empty.astype(np.int64))
            for m, t in times.items()
        }
        for i in range(3)
    }
    courses = [Course(i, (0.0, 0.0), (100.0, 0.0)) for i in range(3)]
    report = summary(results, courses)
    med, total = report["median"], report["total"]
    assert [med[m]["time_s"] for m in times] == [200.0, 210.0, 150.0]
    assert [total[m]["time_s"] for m in times] == [1200.0, 600.0, 480.0]
    assert total["moll"]["distance_m"] == 1200.0
    assert med["moll"]["share_of_oracle_gain"] == pytest.approx((200 - 210) / (200 - 150))
    assert total["moll"]["share_of_oracle_gain"] == pytest.approx((1200 - 600) / (1200 - 480))
    assert total["moll"]["time_change"] == pytest.approx(600 / 1200 - 1)
    assert med["moll"]["courses_faster_than_perception"] == 2
    printed = format_table(report)
    assert "time (s, total)" in printed and "share of the oracle's gain 83%" in printed
    assert "faster on 2 of 3 courses" in printed
