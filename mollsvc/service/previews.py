"""Quick-look PNGs of a scene: the imagery and every feature band, at most `max_px` wide.

Reads use the COG overviews (GDAL picks the level for the requested size), not the cache.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling

from tiles.store import Scene


def _preview_shape(width: int, height: int, max_px: int) -> tuple[int, int]:
    scale = min(1.0, max_px / max(width, height))
    return max(1, round(height * scale)), max(1, round(width * scale))


def write_previews(scene: Scene, out_dir: str | Path, max_px: int = 1024) -> list[Path]:
    """Write image.png and <feature>.png (viridis over [-1, 1], transparent where no data)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for layer in scene.layers.values():
        with rasterio.open(scene.folder / layer.file) as ds:
            shape = _preview_shape(ds.width, ds.height, max_px)
            data = ds.read(out_shape=(ds.count, *shape), resampling=Resampling.nearest, masked=True)
            scales, offsets = ds.scales, ds.offsets
        if layer.kind in ("image", "bw"):
            rgb = np.ma.getdata(data[:3] if layer.kind == "image" else data[[0, 0, 0]])
            if rgb.dtype != np.uint8:
                rgb = (rgb.astype(np.float32) * (255.0 / np.iinfo(rgb.dtype).max)).astype(np.uint8)
            alpha = np.where(np.ma.getmaskarray(data).any(axis=0), 0, 255).astype(np.uint8)
            bgra = np.dstack([rgb[2], rgb[1], rgb[0], alpha])
            path = out / f"{layer.name}.png"
            cv2.imwrite(str(path), bgra)
            written.append(path)
            continue
        for i, band in enumerate(layer.bands):
            values = np.ma.getdata(data[i]).astype(np.float32)
            mask = np.ma.getmaskarray(data[i])
            if layer.kind == "features":
                values = values * scales[i] + offsets[i]
                lo, hi = -1.0, 1.0
            else:
                finite = values[~mask & np.isfinite(values)]
                lo, hi = np.percentile(finite, (1, 99)) if finite.size else (0.0, 1.0)
            grey = np.clip((values - lo) / max(hi - lo, 1e-9) * 255, 0, 255)
            colour = cv2.applyColorMap(np.nan_to_num(grey).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
            alpha = np.where(mask | ~np.isfinite(values), 0, 255).astype(np.uint8)
            name = band if layer.kind == "features" else f"{layer.name}_{band}"
            path = out / f"{name}.png"
            cv2.imwrite(str(path), np.dstack([colour, alpha]))
            written.append(path)
    return written
