"""The simulated vehicle's planning map: what it believes each place costs, in order of trust.

Frames: a planning grid of `factor`×`factor` blocks of scene cells (planning cell (i, j)
covers scene rows i·f … i·f+f-1, cols j·f …). A planning cell's cost is the largest of
its scene cells' costs (conservative: one lethal scene cell blocks the block). Layers:
1. perceived — fused perception: a log-odds of "impassable" accumulated over every
   reading of the block (a reading at or above `blocked_above` adds `lethal_hit`, a
   passable one subtracts `lethal_miss`, clamped to ±`lethal_clamp`), so one misread
   cannot clear an obstacle seen many times (nor block open ground); and the passable
   cost from the closest-range passable reading;
2. prior — the mission's prior where it is confident (or the true map, for the oracle):
   the expected planning weight under the predictive N(μ, σ_p²) of ln cost — with the
   probability P_L that the cell is impassable (ln cost ≥ ln `blocked_above`) it weighs
   as an impassable prediction, otherwise as the cost exp(μ + z·σ_p) for a risk weight z;
3. default_cost — everywhere else (what a vehicle without a prior assumes).
A cell seen by perception is impassable when its log-odds of impassable — the readings'
sum plus, where the prior is confident, the prior's own log-odds ln(P_L / (1 − P_L)) — is
> 0. The prior's log-odds is bounded to [−(`lethal_hit` − `lethal_miss`), `prior_clamp`]
(the oracle's: those bounds):
- below, a prediction sure of open ground clears a lethal misread with one passable
  reading instead of three, yet a single lethal reading still blocks whatever the prior
  (perception's word on an obstacle is never outweighed by a prediction). A misread
  blocking a one-cell passage had sent the oracle, its prior the truth, into dead ends on
  the LiDAR town (README). Unbounded (±5), a prediction sure of open ground outweighed a
  lethal reading, and the over-confident `seed` learner circled for 30 min in front of
  water it had predicted to be road;
- above, a prediction sure of an obstacle is evidence that passable readings must
  outweigh (five for one predicted surely impassable), so a misread at range does not
  open a gap in it; `prior_clamp` < `lethal_clamp`, so readings can always overturn it.
With `recheck_odds` > 0 a seen cell blocks only above it; one whose log-odds is in
(0, `recheck_odds`] — one lethal reading's worth for 3 — weighs as a prediction of
impassable (`prior_cap`), a detour worth taking only to read it again (measured, not the
default: it helps the vehicle without a prior most; README). Cells the operator has told
the truth of (`mark_lethal`, `reveal`) take the readings alone.
The prior never blocks a cell perception has not seen (a prediction can be wrong),
it only makes cells expensive — and at most `prior_cap` per metre: a prediction of
"impassable" that is wrong costs the vehicle a detour, one that is right is confirmed by
perception on approach. The vehicle's default (`mollsvc.sim.drive.DriveParams`) is
`BLOCKED_ABOVE`: a predicted obstacle weighs as much as the costliest reading that is
still passable, so the planner never prefers testing a predicted wall to crossing trees
it has seen passable (with a cap of 1000, below the trees' 10 000, the vehicle circled a
courtyard on the LiDAR town, testing one predicted wall after another, instead of crossing
the hedge before it); and less than the lethal cost `COST_MAX`, which had sent the vehicle
on any detour through unknown ground (measured on the bundled scene before the re-plan
hysteresis: MOLL wandered for 30 min on a course perception alone finished in 13; README).

The planner minimises `objective`: "cost" — the distance-ratio cost itself (cost ×
distance, the seed's); or "time" — seconds per metre at the speed model's speed for the
cost (`mollsvc.costs.speed_mps`), what the vehicle spends if the map is right. Under
"time" a cost at or above `blocked_above` (predicted impassable) keeps its cost-ratio
weight in road seconds, a deterrent, not a block. "cost" is the default: under "time"
trees (crawling, 9.6× open ground instead of 208×) become worth cutting through, and a
vehicle led into them by an uncertain prior crawls while its plans change (measured:
no-progress interventions on the Chesapeake patch; README).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.special import ndtr

from mollsvc.costs import COST_MAX, COST_MIN, ROAD_SPEED_MPS, speed_mps
from mollsvc.planning import InvalidEndpoint, NoPath, least_cost_path
from tiles.grid import GridSpec

OBJECTIVES = ("time", "cost")

BLOCKED_ABOVE = 30000.0
"""A reading (distance ratio) at or above this is an obstacle; below it the ground is
passable, however slowly (trees 10 000)."""


def block_max(values: NDArray, factor: int, fill: float) -> NDArray:
    """(rows, cols) → (ceil(rows/f), ceil(cols/f)) maxima of f×f blocks, padding with fill."""
    rows, cols = values.shape
    h, w = -(-rows // factor), -(-cols // factor)
    padded = np.full((h * factor, w * factor), fill, values.dtype)
    padded[:rows, :cols] = values
    return padded.reshape(h, factor, w, factor).max(axis=(1, 3))


def plan_weight(cost: NDArray, objective: str, blocked_above: float) -> NDArray[np.float64]:
    """Weight per metre of passable costs (distance ratio) under `objective`: seconds per
    metre ("time"; costs ≥ blocked_above: their ratio to road in road seconds) or the cost
    itself ("cost")."""
    cost = np.asarray(cost, np.float64)
    if objective == "cost":
        return cost
    if objective != "time":
        raise ValueError(f"objective must be one of {OBJECTIVES}")
    ratio = cost / (COST_MIN * ROAD_SPEED_MPS)
    return np.where(cost >= blocked_above, ratio, 1.0 / speed_mps(cost))


@dataclass(frozen=True)
class PriorPatch:
    """A prior on the scene grid: window origin (row0, col0); predicted ln cost μ, σ_p (ln
    cost) and confidence (rows, cols), each pixel a block of step×step scene cells."""

    row0: int
    col0: int
    mu: NDArray[np.float32]
    sigma: NDArray[np.float32]
    confident: NDArray[np.bool_]
    step: int = 1


@dataclass
class PlanningMap:
    """grid: the scene grid; factor: scene cells per planning cell along each axis;
    risk_z: the prior's cost is exp(μ + risk_z·σ_p); prior_cap: the most a prior
    prediction weighs as (an impassable prediction included); lethal_*: the fusion's log-odds
    steps and bound (nats); prior_clamp: the upper bound of the prior's log-odds (nats;
    below lethal_clamp, so that readings can always overturn a prediction; its lower bound
    is −(lethal_hit − lethal_miss), so that one lethal reading always blocks); recheck_odds:
    the log-odds (nats, ≥ 0, below lethal_clamp) a seen cell must exceed to block (0: any
    positive)."""

    grid: GridSpec
    factor: int
    default_cost: float = 48.0
    blocked_above: float = BLOCKED_ABOVE
    objective: str = "cost"
    risk_z: float = 0.0
    prior_cap: float = COST_MAX
    lethal_hit: float = 3.0
    lethal_miss: float = 1.0
    lethal_clamp: float = 10.0
    prior_clamp: float = 5.0
    recheck_odds: float = 0.0
    perceived: NDArray[np.float32] = field(init=False)
    perceived_range: NDArray[np.float32] = field(init=False)
    lethal_odds: NDArray[np.float32] = field(init=False)
    """The readings' log-odds of impassable (nats) per planning cell."""
    seen: NDArray[np.bool_] = field(init=False)
    """Planning cells perception has read (whole) at least once."""
    told: NDArray[np.bool_] = field(init=False)
    """Planning cells the operator has told the truth of."""
    prior: NDArray[np.float64] = field(init=False)
    """Planning weight per metre of the prior (NaN: none)."""
    prior_odds: NDArray[np.float32] = field(init=False)
    """The confident prior's log-odds of impassable (nats; 0: no confident prior)."""
    version: int = 0

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}")
        if not 0 <= self.prior_clamp < self.lethal_clamp:
            raise ValueError("prior_clamp must be ≥ 0 and below lethal_clamp")
        if not 0 < self.lethal_miss < self.lethal_hit:
            raise ValueError("lethal_miss must be > 0 and below lethal_hit")
        if not 0 <= self.recheck_odds < self.lethal_clamp:
            raise ValueError("recheck_odds must be ≥ 0 and below lethal_clamp")
        self.shape = (-(-self.grid.height // self.factor), -(-self.grid.width // self.factor))
        self.perceived = np.full(self.shape, np.nan, np.float32)  # passable cost; NaN: none
        self.perceived_range = np.full(self.shape, np.inf, np.float32)
        self.lethal_odds = np.zeros(self.shape, np.float32)
        self.seen = np.zeros(self.shape, bool)
        self.told = np.zeros(self.shape, bool)
        self.prior = np.full(self.shape, np.nan, np.float64)  # NaN: not confident
        self.prior_odds = np.zeros(self.shape, np.float32)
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

    @property
    def blocked(self) -> NDArray[np.bool_]:
        """(rows, cols) planning cells perception, weighed with the prior, believes
        impassable (see the module)."""
        return self._odds() > self.recheck_odds

    def blocked_at(self, flat: NDArray[np.int64]) -> NDArray[np.bool_]:
        """`blocked` of flat planning-cell indices (i · cols + j)."""
        return self._odds(flat) > self.recheck_odds

    def in_doubt_at(self, flat: NDArray[np.int64]) -> NDArray[np.bool_]:
        """Of flat planning-cell indices: blocked by no more than one lethal reading's worth
        of evidence, all told (log-odds in (recheck_odds, lethal_hit]), and not by the
        operator — a block that one more passable reading may lift (the oracle's, or a
        prior sure of open ground: the next one; perception alone: the next three)."""
        odds = self._odds(flat)
        told = self.told.reshape(-1)[flat]
        return (odds > self.recheck_odds) & (odds <= self.lethal_hit) & ~told

    def _odds(self, flat: NDArray[np.int64] | None = None) -> NDArray[np.float32]:
        """Log-odds of impassable (nats): the readings', plus the confident prior's where
        weighed (seen, not told); of flat cell indices, or (rows, cols) of every cell."""
        readings, prior = self.lethal_odds, self.prior_odds
        weigh_prior = self.seen & ~self.told
        if flat is not None:
            readings, prior = readings.reshape(-1)[flat], prior.reshape(-1)[flat]
            weigh_prior = weigh_prior.reshape(-1)[flat]
        return readings + np.where(weigh_prior, prior, 0.0)

    # --- layers ---------------------------------------------------------------------------

    def add_perception(self, rows: NDArray, cols: NDArray, cost: NDArray, rng_m: NDArray) -> None:
        """Scene cells (rows, cols) estimated at cost from range rng_m (m), each once. A
        planning cell all of whose sub-cells were seen reads their largest estimate: it
        moves the cell's log-odds of impassable, and a passable reading at its closest
        range so far becomes its cost."""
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
        whole = seen == size
        cells, worst, near = cells[whole], worst[whole], near[whole]
        before = self._effective(cells)
        lethal = worst >= self.blocked_above
        odds = self.lethal_odds.reshape(-1)
        step = np.where(lethal, self.lethal_hit, -self.lethal_miss).astype(np.float32)
        odds[cells] = np.clip(odds[cells] + step, -self.lethal_clamp, self.lethal_clamp)
        self.seen.reshape(-1)[cells] = True
        held = self.perceived_range.reshape(-1)[cells]
        take = ~lethal & (near <= held + 0.5 * self.resolution)
        self.perceived.reshape(-1)[cells[take]] = worst[take]
        self.perceived_range.reshape(-1)[cells[take]] = np.minimum(near[take], held[take])
        self._changed(before, self._effective(cells))

    def _effective(self, flat: NDArray) -> NDArray:
        """The planning weight of flat cell indices (blocked = inf), as `plan_cost`."""
        return self._weights(
            self.perceived.reshape(-1)[flat], self.prior.reshape(-1)[flat], self._odds(flat)
        )

    def _weights(self, perceived: NDArray, prior: NDArray, odds: NDArray) -> NDArray:
        cost = np.where(np.isfinite(perceived), perceived, self.default_cost)
        weight = plan_weight(cost, self.objective, self.blocked_above)
        weight = np.where(np.isfinite(perceived) | ~np.isfinite(prior), weight, prior)
        if self.recheck_odds > 0:  # in doubt (0 < odds ≤ recheck_odds): a predicted obstacle
            weight = np.where(odds > 0, np.maximum(weight, self._lethal_weight), weight)
        return np.where(odds > self.recheck_odds, np.inf, weight)

    @property
    def _lethal_weight(self) -> float:
        """What a prediction of impassable weighs per metre (at most `prior_cap`)."""
        cap = min(self.prior_cap, COST_MAX)
        return float(plan_weight(np.array(cap), self.objective, self.blocked_above))

    def _changed(self, before: NDArray, after: NDArray) -> None:
        """Bump `version` (the planner re-plans on it) only if a planning weight changed."""
        if not np.array_equal(before, after):
            self.version += 1

    def mark_lethal(self, x: float, y: float) -> None:
        """What the operator reports after an intervention: this cell is impassable."""
        i, j = self.cell_of(x, y)
        self.lethal_odds[i, j] = self.lethal_clamp
        self.told[i, j] = True
        self.version += 1

    def reveal(self, true_cost: NDArray, x: float, y: float, radius_m: float) -> None:
        """Set perception to the truth within radius_m of (x, y) (an operator's guidance)."""
        i0, j0 = self.cell_of(x, y)
        reach = int(radius_m / self.resolution) + 1
        truth = block_max(true_cost, self.factor, COST_MAX)
        ii, jj = np.mgrid[
            max(i0 - reach, 0) : min(i0 + reach + 1, self.shape[0]),
            max(j0 - reach, 0) : min(j0 + reach + 1, self.shape[1]),
        ]
        lethal = truth[ii, jj] >= self.blocked_above
        self.lethal_odds[ii, jj] = np.where(lethal, self.lethal_clamp, -self.lethal_clamp)
        self.perceived[ii, jj] = np.where(lethal, np.nan, truth[ii, jj])
        self.perceived_range[ii, jj] = np.where(lethal, np.inf, 0.0)
        self.told[ii, jj] = True
        self.version += 1

    def set_prior(self, patch: PriorPatch) -> None:
        """A prior patch on the scene grid (`PriorPatch`: μ and σ_p of ln cost and the
        confidence mask, each pixel step×step scene cells). Planning cells wholly inside it
        take the block maximum of the expected weight (see the module) where every sub-cell
        is confident, else lose their prior."""
        # the weight of each patch pixel, then on its step×step scene cells
        weight, p_lethal = self._expected_weight(patch.mu, patch.sigma)
        ok = _cells(patch.confident & np.isfinite(weight), patch.step)
        weight, p_lethal = _cells(weight, patch.step), _cells(p_lethal, patch.step)
        row0, col0, f = patch.row0, patch.col0, self.factor
        i0, j0 = max(-(-row0 // f), 0), max(-(-col0 // f), 0)
        i1 = min((row0 + weight.shape[0]) // f, self.grid.height // f)
        j1 = min((col0 + weight.shape[1]) // f, self.grid.width // f)
        if i1 <= i0 or j1 <= j0:
            return
        r0, c0 = i0 * f - row0, j0 * f - col0
        part = np.s_[r0 : r0 + (i1 - i0) * f, c0 : c0 + (j1 - j0) * f]
        weight, ok, p_lethal = weight[part], ok[part], p_lethal[part]
        shape = (i1 - i0, f, j1 - j0, f)
        worst = np.where(ok, weight, 0).reshape(shape).max(axis=(1, 3))
        likeliest = np.where(ok, p_lethal, 0).reshape(shape).max(axis=(1, 3))
        all_ok = ok.reshape(shape).all(axis=(1, 3))
        ii, jj = np.mgrid[i0:i1, j0:j1]
        flat = (ii * self.shape[1] + jj).ravel()
        before = self._effective(flat)
        self.prior[i0:i1, j0:j1] = np.where(all_ok, worst, np.nan)
        self.prior_odds[i0:i1, j0:j1] = np.where(all_ok, self._log_odds(likeliest), 0.0)
        self._changed(before, self._effective(flat))

    def _log_odds(self, p: NDArray[np.floating]) -> NDArray[np.float32]:
        """ln(p / (1 − p)) (nats), bounded to the prior's (see the module)."""
        p = np.asarray(p, np.float64)
        with np.errstate(divide="ignore"):
            odds = np.log(p) - np.log1p(-p)
        return np.clip(odds, -self._prior_floor, self.prior_clamp).astype(np.float32)

    @property
    def _prior_floor(self) -> float:
        """The most a prior's log-odds may speak for open ground (nats): less than one
        lethal reading."""
        return self.lethal_hit - self.lethal_miss

    def _expected_weight(
        self, mu: NDArray[np.floating], sigma: NDArray[np.floating]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The planning weight of predictions N(μ, σ_p²) of ln cost (see the module), and
        their probability P_L of an impassable cell."""
        m, sd = mu.astype(np.float64), sigma.astype(np.float64)
        cap = min(self.prior_cap, COST_MAX)
        cost = np.clip(np.exp(np.minimum(m + self.risk_z * sd, math.log(COST_MAX))), COST_MIN, None)
        p_lethal = ndtr((m - math.log(self.blocked_above)) / np.maximum(sd, 1e-6))
        passable = plan_weight(
            np.minimum(cost, min(np.nextafter(self.blocked_above, 0), cap)),
            self.objective,
            self.blocked_above,
        )
        return (1 - p_lethal) * passable + p_lethal * self._lethal_weight, p_lethal

    def set_prior_everywhere(self, cost: NDArray[np.floating]) -> None:
        """The whole scene's prior, all confident (the oracle: cost = the truth)."""
        truth = block_max(cost.astype(np.float32), self.factor, COST_MAX)
        self.prior = plan_weight(truth, self.objective, self.blocked_above)
        lethal = truth >= self.blocked_above
        self.prior_odds = np.where(lethal, self.prior_clamp, -self._prior_floor).astype(np.float32)
        self.version += 1

    # --- planning -------------------------------------------------------------------------

    def plan_cost(self) -> NDArray[np.float64]:
        """Planning weight per metre of each planning cell (see `plan_weight`); inf =
        impassable."""
        return self._weights(self.perceived, self.prior, self._odds())

    def plan(self, start: tuple[int, int], goal: tuple[int, int]) -> NDArray[np.int64] | None:
        """Planning cells (n, 2) of the least-cost path, None if there is none."""
        cost = self.plan_cost()
        if not np.isfinite(cost[start]):
            # standing on a cell believed impassable: leave it
            cost[start] = plan_weight(np.array(COST_MAX), self.objective, self.blocked_above)
        try:
            return least_cost_path(cost, start, goal, resolution=self.resolution).cells
        except (InvalidEndpoint, NoPath):
            return None


def _cells(values: NDArray, step: int) -> NDArray:
    """A patch's pixels (rows, cols) of step×step scene cells → (rows·step, cols·step)."""
    return values if step == 1 else np.repeat(np.repeat(values, step, axis=0), step, axis=1)
