"""The vehicle's prior patch: cost, σ_p and confidence on the scene grid around a point."""

from __future__ import annotations

import math
import numbers

import numpy as np
from rasterio.windows import Window

from mollsvc.errors import InvalidParameters
from mollsvc.service.missions import MissionService, Prediction
from tiles.grid import GridSpec, transform_xy

MAX_PATCH_RADIUS_PX = 500
"""The widest prior patch served by default, in its pixels from the centre: 1001 × 1001
pixels (at full resolution 250 m on 0.5 m cells, 1250 m on 2.5 m)."""


def widest_radius_m(
    resolution_m: float, step: int = 1, max_radius_px: int = MAX_PATCH_RADIUS_PX
) -> float:
    """The widest patch (m) of `step`×`step`-cell pixels on a grid of `resolution_m`
    cells: `max_radius_px` pixels — a coarse patch reaches `step` times as far for no
    more pixels."""
    return max_radius_px * step * resolution_m


def prior_patch(
    service: MissionService,
    mission_id: str,
    x: float,
    y: float,
    radius_m: float,
    crs: str | None = None,
    max_radius_px: int = MAX_PATCH_RADIUS_PX,
    step: int = 1,
) -> tuple[Prediction, GridSpec]:
    """The square patch of scene cells covering the circle of `radius_m` around (x, y).

    (x, y) in `crs` (default the scene's); returns the prediction and the patch's grid
    (scene CRS; pixels of `step`×`step` scene cells on the lattice of such blocks from
    the scene's origin, each the prediction at its block's cell (step // 2, step // 2)).
    The radius is at most `max_radius_px` pixels (`widest_radius_m`): a coarse patch
    reaches `step` times as far as a full-resolution one for no more pixels. Cells
    outside the scene come back as NaN cost.
    """
    if not (math.isfinite(x) and math.isfinite(y)):
        raise InvalidParameters("x and y must be finite numbers")
    if isinstance(step, bool) or not isinstance(step, numbers.Integral) or step < 1:
        raise InvalidParameters(f"step must be a whole number of cells ≥ 1, got {step!r}")
    step = int(step)
    record = service.mission(mission_id)
    grid = service.scenes.open(record.scene).grid
    widest = widest_radius_m(grid.resolution, step, max_radius_px)
    if not (0 < radius_m <= widest):
        raise InvalidParameters(
            f"radius must be in (0, {widest:g}] m ({max_radius_px} pixels of "
            f"{step * grid.resolution:g} m at step {step}), got {radius_m:g}"
        )
    sx, sy = transform_xy(np.array([x]), np.array([y]), crs or grid.crs, grid.crs)
    cx, cy = float(sx[0]), float(sy[0])
    left, bottom, right, top = grid.bounds
    if not (left - radius_m < cx < right + radius_m and bottom - radius_m < cy < top + radius_m):
        raise InvalidParameters(
            f"({x:g}, {y:g}) is more than {radius_m:g} m outside scene {record.scene!r}"
        )
    window = grid.window_for_bounds(cx - radius_m, cy - radius_m, cx + radius_m, cy + radius_m)
    if step > 1:  # on the lattice of step×step blocks from the scene's origin
        col0, row0 = (int(window.col_off) // step) * step, (int(window.row_off) // step) * step
        window = Window(
            col0,
            row0,
            int(window.col_off + window.width) - col0,
            int(window.row_off + window.height) - row0,
        )
    pred = service.predict(mission_id, window, record, step)
    return pred, grid.window_grid(pred.window).coarsened(step)
