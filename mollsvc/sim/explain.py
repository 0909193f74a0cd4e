"""Why the vehicle made no progress: what its map got wrong on the true best way.

At a no-progress intervention the vehicle is put back where it made its best progress
(`mollsvc.sim.drive`). From there the true map has a least-cost way to the goal that the
vehicle did not take, and its own plan looks cheaper on its map for one of two reasons, or
both: its map prices cells of the true way above their truth (a lethal misread, a
confident prediction of an obstacle, the default cost where the way is cheaper), or it
prices cells of its own plan below their truth (the default cost over an unseen hedge: a
dead end it has yet to find; a prediction of open ground where a wall stands).
`explain_no_progress` compares the two plans on both maps and lists the most overpriced
cells of the true way and the most underpriced of the own plan, with what each belief
came from:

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
"""A cell whose believed weight is above this × its true weight is overpriced; below its
true weight ÷ this (or passable where the truth is lethal), underpriced."""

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
    own_plan_m, own_plan_cost (None: through a lethal cell), own_plan_believed_cost (all
    three None: no plan on the map); overpriced_cells (on the true way, believed >
    OVERPRICED × truth or blocked), overpriced_by_source (counts per `SOURCES`) and
    `worst`: the `top` overpriced cells whose belief adds the most to the true way's cost;
    underpriced_cells (on the own plan, believed < truth ÷ OVERPRICED, or passable where
    lethal), underpriced_by_source and `worst_underpriced`: the `top` whose belief takes
    the most off the own plan's cost. Each listed cell: {at [x, y], along_m (from `here`),
    believed (None: blocked), true (None: lethal), source}, largest error first.
    {"true_way": None} when the goal cannot be reached on the true map."""
    res = pmap.resolution
    try:
        true_way = least_cost_path(true_weight, here, goal, resolution=res).cells
    except (InvalidEndpoint, NoPath):
        return {"true_way": None}
    believed = pmap.plan_cost()
    sources = belief_sources(pmap)
    own = pmap.plan(here, goal)
    out = {
        "true_way_m": _length(true_way, res),
        "true_way_cost": _cost(true_weight, true_way, res),
        "true_way_believed_cost": _cost(believed, true_way, res),
        "own_plan_m": None if own is None else _length(own, res),
        "own_plan_cost": None if own is None else _cost(true_weight, own, res),
        "own_plan_believed_cost": None if own is None else _cost(believed, own, res),
    }
    over = _wrong_cells(pmap, true_way, believed, true_weight, sources, top, over=True)
    out |= {"overpriced_cells": over[0], "overpriced_by_source": over[1], "worst": over[2]}
    under = (0, dict.fromkeys(SOURCES, 0), [])
    if own is not None:
        under = _wrong_cells(pmap, own, believed, true_weight, sources, top, over=False)
    out |= {
        "underpriced_cells": under[0],
        "underpriced_by_source": under[1],
        "worst_underpriced": under[2],
    }
    return out


def _wrong_cells(
    pmap: PlanningMap,
    way: NDArray[np.int64],
    believed: NDArray[np.float64],
    truth: NDArray[np.float64],
    sources: NDArray[np.str_],
    top: int,
    *,
    over: bool,
) -> tuple[int, dict[str, int], list[dict]]:
    """The cells of `way` (n, 2) whose belief is over- (`over`) or underpriced: how many,
    how many per source, and the `top` whose error weighs the most on the way's cost."""
    i, j = way[:, 0], way[:, 1]
    b, t, source = believed[i, j], truth[i, j], sources[i, j]
    wrong = b > OVERPRICED * t if over else b * OVERPRICED < t  # inf against inf: not
    # each cell carries half of each step it ends (the path-cost convention)
    steps = np.hypot(*np.diff(way, axis=0).T) * pmap.resolution
    share = np.r_[steps, 0.0] / 2 + np.r_[0.0, steps] / 2
    along = np.r_[0.0, np.cumsum(steps)]
    with np.errstate(invalid="ignore"):  # inf − inf where both block: not listed
        error = b - t if over else t - b
    weighed = np.where(np.isfinite(error), error * share, np.inf)
    centres = pmap.centre(way)
    listed = [
        {
            "at": [round(float(v), 2) for v in centres[k]],
            "along_m": round(float(along[k]), 1),
            "believed": _number(b[k]),
            "true": _number(t[k]),
            "source": str(source[k]),
        }
        for k in [k for k in np.argsort(-weighed, kind="stable") if wrong[k]][:top]
    ]
    by_source = {s: int((wrong & (source == s)).sum()) for s in SOURCES}
    return int(wrong.sum()), by_source, listed


def _length(cells: NDArray[np.int64], resolution: float) -> float:
    return round(float(np.hypot(*np.diff(cells, axis=0).T).sum() * resolution), 1)


def _cost(weight: NDArray[np.float64], cells: NDArray[np.int64], resolution: float) -> float | None:
    return _number(path_cost(weight, cells, resolution))


def _number(v: float) -> float | None:
    """A finite value rounded for JSON; None for inf (blocked)."""
    return round(float(v), 2) if np.isfinite(v) else None
