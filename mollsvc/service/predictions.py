"""Writing a mission's prediction as a georeferenced GeoTIFF (COG): cost, σ_p, confidence."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rasterio.windows import Window

from mollsvc.service.missions import MissionService
from tiles.cog import COG_BLOCK, CogWriter

PREDICTION_BANDS = ("cost", "sigma", "confidence")


def write_prediction_tif(
    service: MissionService, mission_id: str, window: Window, out: Path
) -> Path:
    """Predict `window` of the scene grid block by block into a 3-band float32 COG.

    Bands: cost (distance ratio), sigma (σ_p, ln cost), confidence (1 confident, 0 not);
    NaN where the imagery has no features.
    """
    record = service.mission(mission_id)
    grid = service.scenes.open(record.scene).grid.window_grid(window)
    with CogWriter(out, grid, 3, np.float32, nodata=np.nan, descriptions=PREDICTION_BANDS) as w:
        for core, _ in grid.blocks(COG_BLOCK):
            absolute = Window(
                window.col_off + core.col_off,
                window.row_off + core.row_off,
                core.width,
                core.height,
            )
            p = service.predict(mission_id, absolute, record)
            confidence = np.where(np.isnan(p.cost), np.nan, p.confident.astype(np.float32))
            w.write(core, np.stack([p.cost, p.sigma, confidence]))
    return out
