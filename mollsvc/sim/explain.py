"""Why the vehicle made no progress: what its map got wrong on the true best way.

At a no-progress intervention the vehicle is put back where it made its best progress
(`mollsvc.sim.drive`). From there the true map has a least-cost way to the goal that the
vehicle did not take: its planning map prices some cells of that way above their truth —
a lethal misread, a confident prediction of an obstacle, the default cost where the way is
cheaper — so its own plan looks cheaper on the map. `explain_no_progress` compares the
two plans on both maps and lists the cells of the true way whose belief is most
overpriced, with what the belief came from:

- "told": the operator's word (an earlier intervention);
- "perceived": perception's readings (blocked: their log-odds of impassable, with the
  prior's, is above the planner's threshold; else the closest passable reading);
- "prior": the mission's confident prior (the oracle's: the truth);
- "default": nothing known, the planner's default cost.

Weights are the planner's per metre of planning cell (cost × metres under the "cost"
objective, seconds under "time"); positions (x, y) metres in the scene CRS.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mollsvc.planning import InvalidEndpoint, NoPath, least_cost_path, path_cost
from mollsvc.sim.planner import PlanningMap

OVERPRICED = 2.0
"""A cell whose believed weight is above this × its true weight is overpriced."""

SOURCES = ("told", "perceived", "prior", "default")


def belief_sources(pmap: PlanningMap) -> NDArray[np.str_]:
    """(rows, cols) what each planning cell's weight comes from (`SOURCES`, see module)."""
    perceived = np.isfinite(pmap.perceived) | pmap.blocked
    return np.select(
        [pmap.told, perceived, np.isfinite(pmap.prior)],
        ["told", "perceived", "prior"],
        "default",
    )


def explain_no_progress(
    pmap: PlanningMap,
    true_weight: NDArray[np.float64],
    here: tuple[int, int],
    goal: tuple[int, int],
    *,
    top: int = 5,
) -> dict:
    """Compare, from planning cell `here` to `goal`, the true least-cost way (on
    `true_weight`, (rows, cols) the true planning weight per metre, inf where lethal) with
    the vehicle's own plan on `pmap`. JSON-ready:

    true_way_m, true_way_cost, true_way_believed_cost (None: the map blocks it),
    own_plan_m, own_plan_cost, own_plan_believed_cost (None: no plan on the map),
    overpriced_cells (on the true way, believed > OVERPRICED × truth or blocked),
    overpriced_by_source (counts per `SOURCES`), and `worst`: the `top` overpriced cells
    whose belief adds the most to the true way's cost — {at [x, y], along_m (from `here`),
    believed (None: blocked), true, source}, costliest first. {"true_way": None} when the
    goal cannot be reached on the true map."""
    res = pmap.resolution
    try:
        true_way = least_cost_path(true_weight, here, goal, resolution=res).cells
    except (InvalidEndpoint, NoPath):
        return {"true_way": None}
    believed = pmap.plan_cost()
    own = pmap.plan(here, goal)
    out = {
        "true_way_m": _length(true_way, res),
        "true_way_cost": _cost(true_weight, true_way, res),
        "true_way_believed_cost": _cost(believed, true_way, res),
        "own_plan_m": None if own is None else _length(own, res),
        "own_plan_cost": None if own is None else _cost(true_weight, own, res),
        "own_plan_believed_cost": None if own is None else _cost(believed, own, res),
    }
    i, j = true_way[:, 0], true_way[:, 1]
    b, t = believed[i, j], true_weight[i, j]
    over = b > OVERPRICED * t
    source = belief_sources(pmap)[i, j]
    out["overpriced_cells"] = int(over.sum())
    out["overpriced_by_source"] = {s: int((over & (source == s)).sum()) for s in SOURCES}
    # each cell carries half of each step it ends (the path-cost convention)
    steps = np.hypot(*np.diff(true_way, axis=0).T) * res
    share = np.r_[steps, 0.0] / 2 + np.r_[0.0, steps] / 2
    along = np.r_[0.0, np.cumsum(steps)]
    excess = np.where(np.isfinite(b), (b - t) * share, np.inf)
    centres = pmap.centre(true_way)
    out["worst"] = [
        {
            "at": [round(float(v), 2) for v in centres[k]],
            "along_m": round(float(along[k]), 1),
            "believed": _number(b[k]),
            "true": _number(t[k]),
            "source": str(source[k]),
        }
        for k in [k for k in np.argsort(-excess, kind="stable") if over[k]][:top]
    ]
    return out


def _length(cells: NDArray[np.int64], resolution: float) -> float:
    return round(float(np.hypot(*np.diff(cells, axis=0).T).sum() * resolution), 1)


def _cost(weight: NDArray[np.float64], cells: NDArray[np.int64], resolution: float) -> float | None:
    return _number(path_cost(weight, cells, resolution))


def _number(v: float) -> float | None:
    """A finite value rounded for JSON; None for inf (blocked)."""
    return round(float(v), 2) if np.isfinite(v) else None
