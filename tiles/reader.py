"""Window reads of a tiled GeoTIFF served block by block from the paging cache.

A read may have any size and position: blocks it crosses are decoded once and cached;
pixels outside the raster come back masked, filled with the raster's nodata (or 0).
A reader may instead serve one internal overview of the file (`overview_level`: 0 is the
first, half-resolution level), with that level's width, height and transform.
"""

from __future__ import annotations

import math
import queue
from pathlib import Path

import numpy as np
import rasterio
from rasterio.enums import MaskFlags
from rasterio.windows import Window

from tiles.cache import BlockCache


def shared_band_mask(mask: np.ndarray) -> np.ndarray:
    """A (bands, rows, cols) mask as one band broadcast over all when every band's is the
    same (a feature stack's nodata, a dataset mask): a 14-band block then holds 1/14 of the
    mask bytes in the cache. Read-only where broadcast."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 3 or mask.shape[0] < 2 or not (mask[1:] == mask[0]).all():
        return mask
    return np.broadcast_to(mask[:1], mask.shape)


class RasterReader:
    """Reads windows of one raster through a shared `BlockCache`; safe to use from many threads.

    Returned arrays are masked, shaped (bands, rows, cols), in the file's dtype; the mask is
    True where there is no data (outside the raster, nodata, or masked in the file).
    With `overview_level` it reads that internal overview instead (`width`, `height` and
    `transform` are the level's, as GDAL reports them); band metadata is the full raster's.
    """

    def __init__(
        self, path: str | Path, cache: BlockCache, overview_level: int | None = None
    ) -> None:
        self.path = str(path)
        self.cache = cache
        self.overview_level = overview_level
        self._handles: queue.SimpleQueue[rasterio.DatasetReader] = queue.SimpleQueue()
        with rasterio.open(self.path) as ds:
            self.count = ds.count
            self.dtype = np.dtype(ds.dtypes[0])
            self.nodata = ds.nodata
            # GDAL's overview datasets do not carry descriptions, scales or offsets
            self.descriptions = tuple(ds.descriptions)
            self.scales, self.offsets = tuple(ds.scales), tuple(ds.offsets)
            self.crs = ds.crs
            levels = len(ds.overviews(1))
            # where every band's mask is its nodata value, blocks are read without GDAL's
            # mask band (which scans each block a second time) and masked by comparison
            self._mask_by_nodata = self.nodata is not None and all(
                flags == [MaskFlags.nodata] for flags in ds.mask_flag_enums
            )
        if overview_level is not None and not 0 <= overview_level < levels:
            raise ValueError(
                f"{self.path} has overview levels 0–{levels - 1}, not {overview_level}"
                if levels
                else f"{self.path} has no overviews (asked for level {overview_level})"
            )
        with self._open() as ds:
            self.width, self.height = ds.width, ds.height
            self.block_rows, self.block_cols = ds.block_shapes[0]
            self.transform = ds.transform

    def _open(self) -> rasterio.DatasetReader:
        if self.overview_level is None:
            return rasterio.open(self.path)
        return rasterio.open(self.path, overview_level=self.overview_level)

    def _acquire(self) -> rasterio.DatasetReader:
        try:
            return self._handles.get_nowait()
        except queue.Empty:
            return self._open()

    def _load_block(self, block_row: int, block_col: int) -> np.ma.MaskedArray:
        window = Window(
            block_col * self.block_cols,
            block_row * self.block_rows,
            min(self.block_cols, self.width - block_col * self.block_cols),
            min(self.block_rows, self.height - block_row * self.block_rows),
        )
        ds = self._acquire()
        try:
            if not self._mask_by_nodata:
                block = ds.read(window=window, masked=True)
                return np.ma.MaskedArray(block.data, mask=shared_band_mask(block.mask))
            data = ds.read(window=window)
        finally:
            self._handles.put(ds)
        mask = np.isnan(data) if math.isnan(self.nodata) else data == data.dtype.type(self.nodata)
        return np.ma.MaskedArray(data, mask=shared_band_mask(mask))

    def block(self, block_row: int, block_col: int) -> np.ma.MaskedArray:
        """One decoded block (bands, rows, cols), from the cache; read-only."""
        return self.cache.get(
            (self.path, self.overview_level, block_row, block_col),
            lambda: self._load_block(block_row, block_col),
        )

    def decoded_bytes(self) -> int:
        """Bytes the cache would hold for every block of this level (values and a shared
        mask band; a block with masks differing by band holds more)."""
        return self.width * self.height * (self.count * self.dtype.itemsize + 1)

    def preload(self) -> None:
        """Read every block of this level into the cache (blocks it holds stay)."""
        for br in range(-(-self.height // self.block_rows)):
            for bc in range(-(-self.width // self.block_cols)):
                self.block(br, bc)

    def read(self, window: Window, bands: list[int] | None = None) -> np.ma.MaskedArray:
        """Pixels of `window` (integer offsets and sizes, may extend outside the raster).

        `bands` are 0-based band indices (default all). Shape (len(bands), height, width).
        """
        col0, row0 = int(window.col_off), int(window.row_off)
        width, height = int(window.width), int(window.height)
        band_idx = list(range(self.count)) if bands is None else list(bands)
        fill = self.nodata if self.nodata is not None and not math.isnan(self.nodata) else 0
        if np.issubdtype(self.dtype, np.floating):
            fill = np.nan if self.nodata is None else self.nodata
        data = np.full((len(band_idx), height, width), fill, dtype=self.dtype)
        mask = np.ones((len(band_idx), height, width), dtype=bool)
        # a run of consecutive bands is sliced: a list index would gather a temporary copy
        run = band_idx and band_idx == list(range(band_idx[0], band_idx[0] + len(band_idx)))
        bands_src = slice(band_idx[0], band_idx[0] + len(band_idx)) if run else band_idx
        r0, r1 = max(row0, 0), min(row0 + height, self.height)
        c0, c1 = max(col0, 0), min(col0 + width, self.width)
        if r0 < r1 and c0 < c1:
            for br in range(r0 // self.block_rows, (r1 - 1) // self.block_rows + 1):
                for bc in range(c0 // self.block_cols, (c1 - 1) // self.block_cols + 1):
                    blk = self.block(br, bc)
                    by0, bx0 = br * self.block_rows, bc * self.block_cols
                    y0, y1 = max(r0, by0), min(r1, by0 + blk.shape[1])
                    x0, x1 = max(c0, bx0), min(c1, bx0 + blk.shape[2])
                    src = (bands_src, slice(y0 - by0, y1 - by0), slice(x0 - bx0, x1 - bx0))
                    dst = (slice(None), slice(y0 - row0, y1 - row0), slice(x0 - col0, x1 - col0))
                    data[dst] = np.ma.getdata(blk)[src]
                    mask[dst] = np.ma.getmaskarray(blk)[src]
        return np.ma.MaskedArray(data, mask=mask)

    def close(self) -> None:
        """Close the pooled file handles (the reader can still be used; it reopens)."""
        while True:
            try:
                self._handles.get_nowait().close()
            except queue.Empty:
                return

    def read_values(self, window: Window, bands: list[int] | None = None) -> np.ma.MaskedArray:
        """Like `read`, as float32 physical values: stored · scale + offset (per band)."""
        stored = self.read(window, bands)
        band_idx = list(range(self.count)) if bands is None else list(bands)
        scale = np.array([self.scales[b] for b in band_idx], np.float32)[:, None, None]
        offset = np.array([self.offsets[b] for b in band_idx], np.float32)[:, None, None]
        values = np.ma.getdata(stored).astype(np.float32) * scale + offset
        return np.ma.MaskedArray(values, mask=np.ma.getmaskarray(stored))

    def gather(self, rows: np.ndarray, cols: np.ndarray) -> np.ma.MaskedArray:
        """Values (n, bands) float32 at pixels (rows, cols) (n,), decoded with scale/offset;
        masked where outside the raster or without data. Reads each block touched once."""
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        out = np.zeros((len(rows), self.count), np.float32)
        mask = np.ones((len(rows), self.count), bool)
        inside = (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)
        idx = np.flatnonzero(inside)
        if not len(idx):
            return np.ma.MaskedArray(out, mask=mask)
        block_id = (rows[idx] // self.block_rows) * 1_000_000 + cols[idx] // self.block_cols
        order = np.argsort(block_id, kind="stable")
        idx, block_id = idx[order], block_id[order]
        starts = np.flatnonzero(np.r_[True, block_id[1:] != block_id[:-1]])
        scale = np.array(self.scales, np.float32)
        offset = np.array(self.offsets, np.float32)
        for start, stop in zip(starts, np.r_[starts[1:], len(idx)], strict=True):
            sel = idx[start:stop]
            br, bc = int(rows[sel[0]] // self.block_rows), int(cols[sel[0]] // self.block_cols)
            blk = self.block(br, bc)
            r, c = rows[sel] - br * self.block_rows, cols[sel] - bc * self.block_cols
            out[sel] = np.ma.getdata(blk)[:, r, c].T * scale + offset
            mask[sel] = np.ma.getmaskarray(blk)[:, r, c].T
        return np.ma.MaskedArray(out, mask=mask)
