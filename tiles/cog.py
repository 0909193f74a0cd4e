"""Writing Cloud-Optimized GeoTIFFs block by block, so memory depends on block size only.

Blocks go to a temporary uncompressed tiled GeoTIFF beside the target, and each block's
reduced copies go to one temporary file per overview level (512-px blocks downsample
exactly, so overviews are built as the blocks arrive, not by re-reading the raster).
Closing hands both to GDAL's COG driver through a VRT that declares those overviews
(512-px internal blocks, ZSTD) and renames the result into place, so a reader never sees
a half-written file.
"""

from __future__ import annotations

import html
import os
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType

import cv2
import numpy as np
import rasterio
import rasterio.shutil
from affine import Affine
from rasterio.windows import Window

from tiles.grid import GridSpec

COG_BLOCK = 512
GDAL_TYPES = {
    "uint8": "Byte",
    "int8": "Int8",
    "uint16": "UInt16",
    "int16": "Int16",
    "uint32": "UInt32",
    "int32": "Int32",
    "float32": "Float32",
    "float64": "Float64",
}


def overview_factors(width: int, height: int, block: int = COG_BLOCK) -> list[int]:
    """Factors 2, 4, … until the reduced raster fits in one block (GDAL's own rule)."""
    factors, factor = [], 2
    while max(width, height) > block * factor // 2:
        factors.append(factor)
        factor *= 2
    return factors


def cog_options(dtype: np.dtype, count: int) -> dict[str, str]:
    """GDAL COG creation options: ZSTD with a predictor suited to the dtype, given overviews.

    Stacks of many bands (features) are band-interleaved, so reading one band reads only it.
    """
    predictor = "3" if np.issubdtype(dtype, np.floating) else "2"
    return {
        "INTERLEAVE": "BAND" if count > 4 else "PIXEL",
        "BLOCKSIZE": str(COG_BLOCK),
        "COMPRESS": "ZSTD",
        "LEVEL": "1",
        "PREDICTOR": predictor,
        "OVERVIEWS": "FORCE_USE_EXISTING",
        "NUM_THREADS": "ALL_CPUS",
        "BIGTIFF": "IF_SAFER",
    }


def _reduce(data: np.ndarray, factor: int, average: bool) -> np.ndarray:
    """(bands, rows, cols) reduced by `factor` (sizes rounded up): area mean or subsample."""
    if not average:
        return data[:, ::factor, ::factor]
    rows, cols = -(-data.shape[1] // factor), -(-data.shape[2] // factor)
    return np.stack(
        [cv2.resize(band, (cols, rows), interpolation=cv2.INTER_AREA) for band in data]
    ).astype(data.dtype, copy=False)


class CogWriter:
    """Context manager writing a `count`-band raster on `grid` to a COG at `path`.

    `scales`/`offsets` state how stored numbers map to values (value = stored·scale + offset);
    `with_mask` stores a validity mask (for imagery without a nodata value); overviews are
    area means when `average_overviews` (imagery), else every factor-th pixel (nodata-safe).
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
        average_overviews: bool = False,
    ) -> None:
        self.path = Path(path)
        self.grid = grid
        self.count = count
        self.dtype = np.dtype(dtype)
        self.nodata = nodata
        self.descriptions = list(descriptions or [])
        self.scales = list(scales) if scales is not None else None
        self.offsets = list(offsets) if offsets is not None else None
        self.with_mask = with_mask
        self.average = average_overviews
        self._stem = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        self._levels = overview_factors(grid.width, grid.height)
        self._files: list[Path] = []
        self._datasets = [self._open(1)] + [self._open(f) for f in self._levels]

    def _open(self, factor: int) -> rasterio.io.DatasetWriter:
        path = Path(f"{self._stem}.x{factor}.tif")
        self._files.append(path)
        return rasterio.open(
            path,
            "w",
            driver="GTiff",
            width=-(-self.grid.width // factor),
            height=-(-self.grid.height // factor),
            count=self.count,
            dtype=self.dtype,
            crs=self.grid.crs,
            transform=self.grid.transform @ Affine.scale(factor),
            nodata=self.nodata,
            tiled=True,
            blockxsize=COG_BLOCK,
            blockysize=COG_BLOCK,
            interleave="band",
            BIGTIFF="IF_SAFER",
        )

    def write(self, window: Window, data: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Write (bands, rows, cols) `data` at a block-aligned `window`; `valid` (rows, cols).

        Windows must start on multiples of the block size (512 px) so overviews stay exact.
        """
        col, row = int(window.col_off), int(window.row_off)
        if col % COG_BLOCK or row % COG_BLOCK:
            raise ValueError(f"window {window} is not aligned to {COG_BLOCK}-px blocks")
        data = data.astype(self.dtype, copy=False)
        mask = None
        if self.with_mask:
            mask = np.full(data.shape[1:], 255, np.uint8) if valid is None else valid * 255
            mask = mask.astype(np.uint8)
        for factor, ds in zip([1, *self._levels], self._datasets, strict=True):
            reduced = data if factor == 1 else _reduce(data, factor, self.average)
            w = Window(col // factor, row // factor, reduced.shape[2], reduced.shape[1])
            ds.write(reduced, window=w)
            if mask is not None:
                ds.write_mask(mask[::factor, ::factor], window=w)

    def _vrt(self) -> str:
        base, *overviews = self._files
        gt = ", ".join(repr(v) for v in self.grid.transform.to_gdal())
        bands = []
        for b in range(1, self.count + 1):
            parts = [f'<VRTRasterBand dataType="{GDAL_TYPES[self.dtype.name]}" band="{b}">']
            if self.nodata is not None:
                parts.append(f"<NoDataValue>{self.nodata!r}</NoDataValue>")
            if b <= len(self.descriptions):
                parts.append(f"<Description>{html.escape(self.descriptions[b - 1])}</Description>")
            if self.scales is not None:
                parts.append(f"<Scale>{self.scales[b - 1]!r}</Scale>")
            if self.offsets is not None:
                parts.append(f"<Offset>{self.offsets[b - 1]!r}</Offset>")
            parts.append(_source(base, str(b)))
            parts += [_overview(p, str(b)) for p in overviews]
            parts.append("</VRTRasterBand>")
            bands.append("".join(parts))
        mask = ""
        if self.with_mask:
            mask = (
                '<MaskBand><VRTRasterBand dataType="Byte">'
                + _source(base, "mask,1")
                + "".join(_overview(p, "mask,1") for p in overviews)
                + "</VRTRasterBand></MaskBand>"
            )
        return (
            f'<VRTDataset rasterXSize="{self.grid.width}" rasterYSize="{self.grid.height}">'
            f"<SRS>{html.escape(self.grid.crs.to_wkt())}</SRS><GeoTransform>{gt}</GeoTransform>"
            + "".join(bands)
            + mask
            + "</VRTDataset>"
        )

    def close(self) -> None:
        """Finish: convert to COG and move into place."""
        for ds in self._datasets:
            ds.close()
        vrt = Path(f"{self._stem}.vrt")
        staged = Path(f"{self._stem}.cog.tif")
        try:
            vrt.write_text(self._vrt())
            rasterio.shutil.copy(vrt, staged, driver="COG", **cog_options(self.dtype, self.count))
            os.replace(staged, self.path)
        finally:
            for p in [*self._files, vrt, staged]:
                p.unlink(missing_ok=True)
                Path(f"{p}.msk").unlink(missing_ok=True)

    def abort(self) -> None:
        """Discard everything written."""
        for ds in self._datasets:
            ds.close()
        for p in self._files:
            p.unlink(missing_ok=True)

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


def _source(path: Path, band: str) -> str:
    return (
        f'<SimpleSource><SourceFilename relativeToVRT="0">{html.escape(str(path))}'
        f"</SourceFilename><SourceBand>{band}</SourceBand></SimpleSource>"
    )


def _overview(path: Path, band: str) -> str:
    return (
        f'<Overview><SourceFilename relativeToVRT="0">{html.escape(str(path))}'
        f"</SourceFilename><SourceBand>{band}</SourceBand></Overview>"
    )
