"""Compressing prior costs onto the integer scales robot planners read (pure arrays).

Both scales are logarithmic in cost, as costs are distance ratios:
- `occupancy` (nav_msgs/OccupancyGrid, int8): 1 … 99 for cost 16 … just below lethal,
  100 for lethal (cost at COST_MAX after clipping), -1 for unknown (no features or not
  confident);
- `nav2` (nav2 costmap_2d, uint8): 0 … 252 for cost 16 … just below lethal, 254 lethal
  (LETHAL_OBSTACLE), 255 unknown (NO_INFORMATION).
Level i of n covers ln cost in [ln 16 + i·Δ, ln 16 + (i+1)·Δ), Δ = (ln COST_MAX − ln COST_MIN) / n.
"""

from __future__ import annotations

import numpy as np

from mollsvc.costs import COST_MAX, LOG_COST_MAX, LOG_COST_MIN, to_log_cost

SCALES = ("occupancy", "nav2")


def _levels(cost: np.ndarray, n: int) -> np.ndarray:
    frac = (to_log_cost(np.nan_to_num(cost, nan=1.0)) - LOG_COST_MIN) / (
        LOG_COST_MAX - LOG_COST_MIN
    )
    return np.clip(np.floor(frac * n), 0, n - 1).astype(np.int64)


def to_scale(cost: np.ndarray, known: np.ndarray, scale: str) -> np.ndarray:
    """Costs (distance ratio) → the integer `scale`; `known` False marks unknown cells."""
    lethal = np.nan_to_num(cost, nan=0.0) >= COST_MAX
    if scale == "occupancy":
        out = 1 + _levels(cost, 99)
        out = np.where(lethal, 100, out)
        return np.where(known, out, -1).astype(np.int8)
    if scale == "nav2":
        out = _levels(cost, 253)
        out = np.where(lethal, 254, out)
        return np.where(known, out, 255).astype(np.uint8)
    raise ValueError(f"unknown cost scale {scale!r}; accepted: {', '.join(SCALES)}")
