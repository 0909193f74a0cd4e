"""Whole-scene cost-map export in parts: row bands predicted independently (one chunk task
each, on any worker), then written as one COG with overviews.

Part files are float32 .npy arrays (3, rows, width) holding cost, σ_p and confidence for a
band of scene rows; the export COG has those three bands (see `write_prediction_tif`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from rasterio.windows import Window

from mollsvc.service.missions import MissionService
from mollsvc.service.predictions import PREDICTION_BANDS
from tiles.cog import COG_BLOCK, CogWriter

DEFAULT_BAND_ROWS = 4 * COG_BLOCK


def plan_bands(height: int, width: int, band_rows: int = DEFAULT_BAND_ROWS) -> list[Window]:
    """Row bands covering a (height, width) scene grid; `band_rows` a multiple of 512."""
    band_rows = max(COG_BLOCK, band_rows // COG_BLOCK * COG_BLOCK)
    return [Window(0, r, width, min(band_rows, height - r)) for r in range(0, height, band_rows)]


def predict_band(service: MissionService, mission_id: str, band: Window) -> np.ndarray:
    """Cost, σ_p and confidence (3, rows, cols) float32 of a band, block by block."""
    record = service.mission(mission_id)
    out = np.empty((3, int(band.height), int(band.width)), np.float32)
    for c0 in range(0, int(band.width), 2 * COG_BLOCK):
        w = Window(
            band.col_off + c0, band.row_off, min(2 * COG_BLOCK, band.width - c0), band.height
        )
        p = service.predict(mission_id, w, record)
        confidence = np.where(np.isnan(p.cost), np.nan, p.confident.astype(np.float32))
        out[:, :, c0 : c0 + int(w.width)] = np.stack([p.cost, p.sigma, confidence])
    return out


def assemble_costmap(
    service: MissionService, mission_id: str, parts: list[tuple[Window, Path]], out: Path
) -> Path:
    """Write the part files (band window, .npy path) as one 3-band float32 COG at `out`."""
    record = service.mission(mission_id)
    grid = service.scenes.open(record.scene).grid
    with CogWriter(out, grid, 3, np.float32, nodata=np.nan, descriptions=PREDICTION_BANDS) as w:
        for band, path in parts:
            data = np.load(path, mmap_mode="r")
            for r0 in range(0, int(band.height), COG_BLOCK):
                rows = min(COG_BLOCK, int(band.height) - r0)
                w.write(
                    Window(0, band.row_off + r0, band.width, rows),
                    np.ascontiguousarray(data[:, r0 : r0 + rows]),
                )
    return out
