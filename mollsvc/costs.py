"""The traversal-cost transform: the one place that knows the cost range and its log scale.

A perception cost is a distance ratio (16 = road, 48 = three times as bad). The learner works
in y = ln(cost) with cost clipped to [COST_MIN, COST_MAX]; errors are log-scale MAE. Import
these names instead of repeating the range or the transform anywhere else.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

COST_MIN = 16
"""Smallest cost (road), dimensionless distance ratio."""

COST_MAX = 65535
"""Largest cost (lethal / untraversable)."""

LOG_COST_MIN = math.log(COST_MIN)
"""ln(COST_MIN), the smallest log cost."""

LOG_COST_MAX = math.log(COST_MAX)
"""ln(COST_MAX), the largest log cost."""

LOG_COST_THRESHOLDS = np.linspace(LOG_COST_MIN, LOG_COST_MAX, 34)[1:-1]
"""ln-cost thresholds (32,) of a median-serving learner's regressions of 1[ln cost ≤ t]:
evenly spaced inside the log range (0.25 apart), none fitted to a cost table."""

COST_REJECT_ABOVE = 1e6
"""Reported costs above this are treated as garbage (sentinels, overflow), not as lethal.

Costs in (COST_MAX, COST_REJECT_ABOVE] are plausible saturated readings and are clipped to
COST_MAX; anything larger is more than an order of magnitude beyond the scale and is rejected
by `valid_cost_mask`.
"""


def _as_float(values: ArrayLike) -> NDArray[np.floating]:
    """values as an array, keeping a float dtype and turning anything else into float64."""
    values = np.asarray(values)
    return values if np.issubdtype(values.dtype, np.floating) else values.astype(np.float64)


def to_log_cost(cost: ArrayLike) -> NDArray[np.floating]:
    """ln(clip(cost, COST_MIN, COST_MAX)), elementwise.

    cost: any shape, distance ratio. Float dtypes are kept (float32 stays float32); integers
    give float64. NaN stays NaN: filter samples with `valid_cost_mask` first.
    """
    return np.log(np.clip(_as_float(cost), COST_MIN, COST_MAX))


def from_log_cost(y: ArrayLike) -> NDArray[np.floating]:
    """exp(y) clipped to [COST_MIN, COST_MAX], elementwise; the inverse of `to_log_cost`.

    y: any shape, ln cost. Float dtypes are kept; NaN stays NaN. Clipping y first avoids
    overflow; clipping again absorbs the last-ulp rounding of exp at the bounds.
    """
    y = _as_float(y)
    return np.clip(np.exp(np.clip(y, LOG_COST_MIN, LOG_COST_MAX)), COST_MIN, COST_MAX)


def valid_cost_mask(cost: ArrayLike) -> NDArray[np.bool_]:
    """True where a reported cost can be used as a label: finite, > 0 and <= COST_REJECT_ABOVE.

    cost: any shape. Valid costs below COST_MIN or above COST_MAX are fine; `to_log_cost`
    clips them. Zero, negative, NaN, infinite and absurdly large values are rejected.
    """
    cost = np.asarray(cost, dtype=np.float64)
    return np.isfinite(cost) & (cost > 0) & (cost <= COST_REJECT_ABOVE)


ROAD_SPEED_MPS = 5.0
"""Speed on road (cost COST_MIN), m/s."""

MIN_SPEED_MPS = 0.3
"""Crawling speed, m/s: the floor of the speed model (dense vegetation and worse)."""


def speed_mps(cost: ArrayLike) -> NDArray[np.float64]:
    """The cost→speed model (m/s) of route estimates and the simulated vehicle:
    speed = max(MIN_SPEED_MPS, ROAD_SPEED_MPS·√(COST_MIN / cost)) — road 5 m/s, cost 48
    2.9 m/s, cost 1 600 0.5 m/s, cost ≥ ~4 400 crawling at 0.3 m/s."""
    cost = np.maximum(np.asarray(cost, np.float64), COST_MIN)
    return np.maximum(MIN_SPEED_MPS, ROAD_SPEED_MPS * np.sqrt(COST_MIN / cost))
