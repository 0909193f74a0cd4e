"""Writing Cloud-Optimized GeoTIFFs block by block, so memory depends on block size only.

Blocks go to a temporary uncompressed tiled GeoTIFF beside the target; closing converts it
with GDAL's COG driver (512-px internal blocks, overviews, compression) and renames it into
place, so a reader never sees a half-written file.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import numpy as np
import rasterio
import rasterio.shutil
from rasterio.windows import Window

from tiles.grid import GridSpec

COG_BLOCK = 512


def cog_options(dtype: np.dtype, resampling: str) -> dict[str, str]:
    """GDAL COG creation options: ZSTD with a predictor suited to the dtype, overviews."""
    predictor = "3" if np.issubdtype(dtype, np.floating) else "2"
    return {
        "BLOCKSIZE": str(COG_BLOCK),
        "COMPRESS": "ZSTD",
        "LEVEL": "1",
        "PREDICTOR": predictor,
        "OVERVIEWS": "AUTO",
        "OVERVIEW_RESAMPLING": resampling,
        "NUM_THREADS": "ALL_CPUS",
        "BIGTIFF": "IF_SAFER",
    }


class CogWriter:
    """Context manager writing a `count`-band raster on `grid` to a COG at `path`.

    `scales`/`offsets` state how stored integers map to values (value = stored·scale + offset);
    `with_mask` stores a per-dataset validity mask (for imagery without a nodata value).
    """

    def __init__(
        self,
        path: str | Path,
        grid: GridSpec,
        count: int,
        dtype: str | np.dtype,
        *,
        nodata: float | None = None,
        descriptions: Sequence[str] | None = None,
        scales: Sequence[float] | None = None,
        offsets: Sequence[float] | None = None,
        with_mask: bool = False,
        overview_resampling: str = "AVERAGE",
    ) -> None:
        self.path = Path(path)
        self.dtype = np.dtype(dtype)
        self.with_mask = with_mask
        self.overview_resampling = overview_resampling
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.part.tif")
        self._ds = rasterio.open(
            self._tmp,
            "w",
            driver="GTiff",
            width=grid.width,
            height=grid.height,
            count=count,
            dtype=self.dtype,
            crs=grid.crs,
            transform=grid.transform,
            nodata=nodata,
            tiled=True,
            blockxsize=COG_BLOCK,
            blockysize=COG_BLOCK,
            BIGTIFF="IF_SAFER",
        )
        if descriptions:
            for i, name in enumerate(descriptions, start=1):
                self._ds.set_band_description(i, name)
        if scales is not None:
            self._ds.scales = tuple(scales)
        if offsets is not None:
            self._ds.offsets = tuple(offsets)

    def write(self, window: Window, data: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Write (bands, rows, cols) `data` at `window`; `valid` (rows, cols) bool if masked."""
        self._ds.write(data.astype(self.dtype, copy=False), window=window)
        if self.with_mask:
            mask = np.full(data.shape[1:], 255, np.uint8) if valid is None else valid * 255
            self._ds.write_mask(mask.astype(np.uint8), window=window)

    def close(self) -> None:
        """Finish: convert to COG and move into place."""
        self._ds.close()
        staged = self.path.with_name(f".{self.path.name}.{os.getpid()}.cog.tif")
        try:
            rasterio.shutil.copy(
                self._tmp,
                staged,
                driver="COG",
                **cog_options(self.dtype, self.overview_resampling),
            )
            os.replace(staged, self.path)
        finally:
            self._tmp.unlink(missing_ok=True)
            staged.unlink(missing_ok=True)

    def abort(self) -> None:
        """Discard everything written."""
        self._ds.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> CogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
