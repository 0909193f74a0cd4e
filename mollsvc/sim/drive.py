"""One simulated run: the vehicle perceives, (optionally) learns through the service,
plans and drives from a start to a goal; time, distance and interventions are counted.

Modes: "perception" — perceived costs, `default_cost` elsewhere; "moll" — also the
mission's prior where confident, samples pushed every `push_every_s` and a prior patch
pulled every `prior_every_s` (and, every `far_every_s` just before it, a coarse far patch
of up to `far_radius_m`, `DriveParams.far_radius`: beyond the near patch the planner
then weighs the prior too, instead of the default cost — where the near patch reaches,
it overrides the far one); "oracle" —
the true cost map as a confident prior everywhere (the limit of what any prior can give).

Vehicle model: speed = `mollsvc.costs.speed_mps` of the true cost of the cell it is in;
it follows the planned path through planning-cell centres. Re-plans every `replan_s` and
whenever its map says the next part of the path became impassable — unless no more than
one lethal reading's worth of evidence blocks it (`PlanningMap.in_doubt_at`): then, for up
to `reread_s`, it keeps its path, driving on no further than the centre before the
blocked cell, while perception reads the cell again (a misread at the edge of the
sensor's range, in a passage one cell wide, had sent it — the oracle too — on a detour of
a kilometre; standing still instead cost perception alone a fifth of a second at every
obstacle it came upon). A re-plan keeps the
path it follows unless that path now costs more than (1 + `replan_hysteresis`) × the new
plan (both on the map now): a map that changes a little every pull (a learning
prior) then does not turn the vehicle back and forth between two near-equal routes.

Interventions (counted, the run continues):
- entering a lethal cell (true cost ≥ LETHAL_COST): the operator moves the vehicle back
  to its last safe pose (where it was at the start of that tick) and marks the cell;
- no progress — the least cost to the goal on the true map, under the planner's objective
  (the cost to go on `true_weight`: a detour the true map makes worth it is progress), not
  improved by that of 1 m of road for `stuck_s` seconds — the operator moves the vehicle
  back to the pose of its best progress and shows it the true costs within
  `guide_radius_m`. (With a perfect map and perception the vehicle makes progress with
  every step it drives.) The event says why (`mollsvc.sim.explain`): what the map, as it
  was then, got wrong on the true best way from that pose.
A run that has not reached the goal after `max_time_s` ends unfinished.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from mollsvc.costs import COST_MIN, speed_mps
from mollsvc.planning import cost_to_go, path_cost
from mollsvc.sim.explain import explain_no_progress
from mollsvc.sim.perception import Perception, Sensor
from mollsvc.sim.planner import BLOCKED_ABOVE, PlanningMap, PriorPatch, block_max, plan_weight
from mollsvc.sim.world import LETHAL_COST, World
from tiles.grid import GridSpec

MODES = ("perception", "moll", "oracle")


class PriorClient(Protocol):
    """The service as the vehicle sees it (HTTP on loopback, or in-process)."""

    def push(self, batch_id: str, rows: NDArray, vehicle: tuple[float, float]) -> None: ...

    def prior(self, x: float, y: float, radius_m: float, step: int = 1) -> PriorPatch: ...


@dataclass(frozen=True)
class DriveParams:
    """tick_hz: perception and control rate; push_range_m: samples pushed (≤ the
    service's max range); push_every_s: how often the samples gathered since the last
    push are sent as one batch (a tick: every tick's own batch; at most prior_every_s, so
    every prior pull sees every sample sensed before it); prior_every_s / patch_radius_m:
    the prior pulls; far_radius_m / far_resolution_m / far_every_s: a coarse wider patch
    pulled just before the near one (0: none), so the planner sees the prior beyond the
    near patch too (the near patch overrides it where both reach); replan_s;
    replan_hysteresis: a new plan replaces the path followed only if that path costs more
    than (1 + this) × the new plan;
    planning_resolution_m: planning cell size (a whole number of scene cells);
    default_cost: assumed where nothing is known; objective, risk_z, prior_cap (default:
    a predicted obstacle weighs as the costliest passable reading, `BLOCKED_ABOVE`),
    recheck_odds: the planner's (`PlanningMap`); reread_s: how long the vehicle keeps its
    path, up to the cell before, while it reads again a cell ahead that one lethal
    reading's worth of evidence blocks, before it plans round it (0: never);
    goal_radius_m; stuck_s; guide_radius_m; max_time_s."""

    tick_hz: float = 5.0
    push_range_m: float = 12.0
    push_every_s: float = 0.2
    prior_every_s: float = 2.0
    patch_radius_m: float = 75.0
    far_radius_m: float = 1000.0
    far_resolution_m: float = 2.5
    far_every_s: float = 10.0
    replan_s: float = 2.0
    replan_hysteresis: float = 0.25
    planning_resolution_m: float = 1.0
    default_cost: float = 48.0
    objective: str = "cost"
    risk_z: float = 0.0
    prior_cap: float = BLOCKED_ABOVE
    recheck_odds: float = 0.0
    reread_s: float = 1.0
    goal_radius_m: float = 2.0
    stuck_s: float = 120.0
    guide_radius_m: float = 30.0
    max_time_s: float = 1800.0

    def far_step(self, resolution_m: float) -> int:
        """Scene cells (of `resolution_m`) per far-patch pixel along each axis."""
        return max(1, round(self.far_resolution_m / resolution_m))

    def far_radius(self, grid: GridSpec, x: float, y: float) -> float:
        """The far patch's radius (m) at (x, y) in the scene CRS: `far_radius_m`, or less
        where that already reaches past the scene's farthest edge (plus one far pixel) —
        the patch is a square, and beyond the scene it holds only NaN."""
        left, bottom, right, top = grid.bounds
        reach = max(x - left, right - x, y - bottom, top - y)
        return min(self.far_radius_m, reach + self.far_step(grid.resolution) * grid.resolution)


@dataclass
class RunResult:
    mode: str
    finished: bool
    time_s: float
    distance_m: float
    replans: int
    track: NDArray[np.float64] = field(repr=False)
    """Positions (n, 2) x, y each tick; a NaN row where the operator moved the vehicle."""
    visited: NDArray[np.int64] = field(repr=False)
    """Planning cells (n, 2) whose centres the vehicle passed, in order, from the start's."""
    events: list[dict] = field(default_factory=list, repr=False)
    """The interventions in order: {"t_s", "kind" ("lethal" | "stuck"), "at": [x, y] where
    the vehicle was, "to": [x, y] where the operator put it} (metres, scene CRS); a
    "stuck" one also "explained" (`mollsvc.sim.explain.explain_no_progress`)."""
    rereads: int = 0
    """How often the vehicle kept its path to read again a cell ahead blocked in doubt."""

    @property
    def interventions(self) -> int:
        return len(self.events)

    @property
    def lethal_entries(self) -> int:
        return sum(e["kind"] == "lethal" for e in self.events)

    @property
    def stuck_events(self) -> int:
        return sum(e["kind"] == "stuck" for e in self.events)

    @property
    def speed_mps(self) -> float:
        return self.distance_m / self.time_s if self.time_s > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "finished": self.finished,
            "time_s": round(self.time_s, 2),
            "distance_m": round(self.distance_m, 2),
            "speed_mps": round(self.speed_mps, 3),
            "interventions": self.interventions,
            "lethal_entries": self.lethal_entries,
            "stuck_events": self.stuck_events,
            "replans": self.replans,
            "rereads": self.rereads,
            "events": self.events,
        }


def drive(
    world: World,
    start: tuple[float, float],
    goal: tuple[float, float],
    mode: str,
    *,
    client: PriorClient | None = None,
    params: DriveParams | None = None,
    perception: Perception | None = None,
    seed: int = 0,
    on_tick=None,
    run_id: str | None = None,
) -> RunResult:
    """Drive from `start` to `goal` (x, y metres in the scene CRS) in `mode`. The sample
    batches' ids are `<run_id>-t<tick>` (run_id: a new random one by default), so that one
    mission driven over several runs learns every run's batches: the service drops a batch
    whose id it has applied before (a retry)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}")
    if mode == "moll" and client is None:
        raise ValueError("the moll mode needs a client of the service")
    params = params or DriveParams()
    perception = perception or Perception()
    rng = np.random.default_rng(seed)
    run_id = run_id or uuid.uuid4().hex[:12]
    factor = max(1, round(params.planning_resolution_m / world.grid.resolution))
    pmap = PlanningMap(
        world.grid,
        factor,
        params.default_cost,
        objective=params.objective,
        risk_z=params.risk_z,
        prior_cap=params.prior_cap,
        recheck_odds=params.recheck_odds,
    )
    if mode == "oracle":
        pmap.set_prior_everywhere(world.cost)
    sensor = Sensor(world, perception)
    dt = 1.0 / params.tick_hz
    pos = np.array(start, np.float64)
    goal_xy = np.array(goal, np.float64)
    goal_cell = pmap.cell_of(*goal)
    track = [pos.copy()]
    visited = [pmap.cell_of(*pos)]
    t, distance, tick = 0.0, 0.0, 0
    replans = 0
    path: NDArray[np.float64] | None = None
    next_plan, next_prior, next_push, next_far = 0.0, 0.0, 0.0, 0.0
    far_step = params.far_step(world.grid.resolution)
    unsent: list[NDArray[np.float64]] = []
    truth = true_weight(world, pmap)
    remaining = cost_to_go(truth, goal_cell, resolution=pmap.resolution)
    step = float(plan_weight(np.array(COST_MIN), pmap.objective, pmap.blocked_above))
    best_dist, best_pose, best_t = remaining[pmap.cell_of(*pos)], pos.copy(), 0.0
    planned_version = -1
    doubt_since: float | None = None  # since when a block in doubt has kept the path
    rereads = 0
    events: list[dict] = []
    while t < params.max_time_s:
        if math.dist(pos, goal_xy) <= params.goal_radius_m:
            return _result(mode, True, t, distance, replans, track, visited, events, rereads)
        # perceive (and teach the service what the vehicle sees nearby)
        samples = sensor.sense(pos[0], pos[1], rng)
        rows, cols = world.grid.xy_to_rowcol(samples[:, 0], samples[:, 1])
        pmap.add_perception(rows, cols, samples[:, 2], samples[:, 3])
        if mode == "moll":
            unsent.append(samples[samples[:, 3] <= params.push_range_m])
            if t >= next_push or t >= next_prior:
                client.push(
                    f"{run_id}-t{tick:06d}", np.vstack(unsent), (float(pos[0]), float(pos[1]))
                )
                unsent.clear()
                next_push = t + min(params.push_every_s, params.prior_every_s) - 1e-9
            if t >= next_prior:
                if params.far_radius_m > 0 and t >= next_far:
                    radius = params.far_radius(world.grid, pos[0], pos[1])
                    pmap.set_prior(client.prior(pos[0], pos[1], radius, far_step))
                    next_far = t + params.far_every_s - 1e-9
                pmap.set_prior(client.prior(pos[0], pos[1], params.patch_radius_m))
                next_prior = t + params.prior_every_s
        # plan (or keep the path and read again a cell ahead blocked in doubt)
        ahead = _flat_cells(pmap, path[:8] if path is not None else np.empty((0, 2)))
        blocked = pmap.blocked_at(ahead)
        blocked_ahead = bool(blocked.any())
        rereading = False
        if not blocked_ahead:
            doubt_since = None  # (a block read again and lifted: the next one is new)
        elif params.reread_s > 0 and pmap.in_doubt_at(ahead[blocked]).all():
            if doubt_since is None:
                doubt_since, rereads = t, rereads + 1
            rereading = t - doubt_since < params.reread_s
        if not rereading and (path is None or t >= next_plan or blocked_ahead):
            doubt_since = None
            if pmap.version != planned_version or path is None or blocked_ahead:
                here = pmap.cell_of(*pos)
                if tuple(visited[-1]) != here:  # re-planned between two centres
                    visited.append(here)
                cells = pmap.plan(here, goal_cell)
                if _keep(pmap, path, here, cells, blocked_ahead, params.replan_hysteresis):
                    cells = None  # (path stays)
                else:
                    path = None
                if cells is not None:
                    path = waypoints(pmap, cells, goal_xy)
                planned_version = pmap.version
                replans += 1
            next_plan = t + params.replan_s
        # move
        safe = pos.copy()
        if path is not None and len(path):
            budget = float(speed_mps(world.cost_at(*pos))[()]) * dt
            # re-reading: on up to the centre before the first cell blocked, not into it
            free = int(np.argmax(blocked)) if rereading else len(path)
            pos, reached, left, moved = _advance(pos, path[:free], budget)
            path = np.vstack([left, path[free:]])
            distance += moved
            visited.extend(pmap.cell_of(x, y) for x, y in reached)
        tick += 1
        t = tick * dt  # (not t += dt: no drift over thousands of ticks)
        if world.cost_at(*pos) >= LETHAL_COST:
            events.append(_event(t, "lethal", pos, safe))
            pmap.mark_lethal(*pos)
            distance -= math.dist(pos, safe)
            pos, path = safe, None
            track.append(np.full(2, np.nan))  # the operator moved it: break the track
        d = remaining[pmap.cell_of(*pos)]
        if d < best_dist - step:  # 1 m of road closer
            best_dist, best_pose, best_t = d, pos.copy(), t
        elif t - best_t >= params.stuck_s:
            why = explain_no_progress(pmap, truth, pmap.cell_of(*best_pose), goal_cell)
            events.append(_event(t, "stuck", pos, best_pose) | {"explained": why})
            pos, path, best_t = best_pose.copy(), None, t
            track.append(np.full(2, np.nan))
            pmap.reveal(world.cost, pos[0], pos[1], params.guide_radius_m)
        track.append(pos.copy())
        if on_tick is not None:
            on_tick(t, pos)
    return _result(mode, False, t, distance, replans, track, visited, events, rereads)


def true_weight(world: World, pmap: PlanningMap) -> NDArray[np.float64]:
    """(rows, cols) the true planning weight per metre of each planning cell under the
    planner's objective; inf where lethal."""
    true_cost = block_max(world.cost, pmap.factor, LETHAL_COST)
    weight = plan_weight(true_cost, pmap.objective, pmap.blocked_above)
    weight[true_cost >= LETHAL_COST] = np.inf
    return weight


def _result(mode, finished, t, distance, replans, track, visited, events, rereads) -> RunResult:
    return RunResult(
        mode,
        finished,
        t,
        distance,
        replans,
        np.array(track),
        np.array(visited, np.int64),
        events,
        rereads,
    )


def _event(t: float, kind: str, at: NDArray[np.float64], to: NDArray[np.float64]) -> dict:
    """One intervention for `RunResult.events` (positions rounded to centimetres)."""
    return {
        "t_s": round(t, 2),
        "kind": kind,
        "at": [round(float(v), 2) for v in at],
        "to": [round(float(v), 2) for v in to],
    }


def waypoints(
    pmap: PlanningMap, cells: NDArray[np.int64], goal_xy: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The points (x, y) the vehicle drives through to follow the plan `cells` (from the
    cell it is in): the cell centres, ending on the goal itself. Its own cell's centre
    comes first only when the first step is diagonal — a straight line from off-centre to
    a diagonal neighbour could cut a blocked corner, while one to an edge neighbour stays
    inside the two cells (their union is a rectangle). Going back to the centre on every
    re-plan would hold a vehicle crawling through a large cell (0.3 m/s in trees: 4 s to
    the edge of a 2.5 m cell) in place while its map changes every 2 s."""
    points = np.vstack([pmap.centre(cells)[:-1], goal_xy[None]])
    if len(cells) > 1 and np.abs(cells[1] - cells[0]).sum() == 1:
        return points[1:]
    return points


def _keep(
    pmap: PlanningMap,
    path: NDArray[np.float64] | None,
    here: tuple[int, int],
    cells: NDArray[np.int64] | None,
    blocked_ahead: bool,
    hysteresis: float,
) -> bool:
    """Whether to keep following `path` (waypoints ahead) rather than the new plan `cells`
    (from `here`): only if it is not blocked and costs at most (1 + `hysteresis`) × the new
    plan, both on the map now."""
    if hysteresis <= 0 or path is None or blocked_ahead or cells is None or len(path) == 0:
        return False
    ahead = np.array([here, *(pmap.cell_of(x, y) for x, y in path)], np.int64)
    ahead = ahead[np.r_[True, np.any(ahead[1:] != ahead[:-1], axis=1)]]
    if len(ahead) < 2:  # already in the goal's cell, heading for the goal
        return True
    cost = pmap.plan_cost()
    kept = path_cost(cost, ahead, pmap.resolution)
    return bool(
        np.isfinite(kept) and kept <= (1 + hysteresis) * path_cost(cost, cells, pmap.resolution)
    )


def _flat_cells(pmap: PlanningMap, points: NDArray[np.float64]) -> NDArray[np.int64]:
    """The flat planning-cell indices (i · cols + j) of points (n, 2) x, y."""
    cells = np.array([pmap.cell_of(x, y) for x, y in points], np.int64).reshape(-1, 2)
    return cells[:, 0] * pmap.shape[1] + cells[:, 1]


def _advance(
    pos: NDArray[np.float64], path: NDArray[np.float64], budget: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float]:
    """Move up to `budget` metres along the polyline `path` (waypoints ahead): the new
    position, the waypoints reached, those still ahead, the metres moved."""
    moved = 0.0
    i = 0
    while i < len(path) and budget > 1e-9:
        step = path[i] - pos
        length = float(np.hypot(*step))
        if length <= budget:
            pos, budget, moved, i = path[i].copy(), budget - length, moved + length, i + 1
        else:
            pos = pos + step * (budget / length)
            moved += budget
            budget = 0.0
    return pos, path[:i], path[i:], moved
