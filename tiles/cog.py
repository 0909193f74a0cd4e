"""Writing Cloud-Optimized GeoTIFFs block by block, so memory depends on block size only.

Each block written is encoded (TIFF predictor + ZSTD) on a small thread pool while the
caller goes on computing, and spooled to a temporary file per resolution level. Overviews
are built as the blocks arrive: 512-px blocks downsample exactly, so every block's reduced
copy lands in one pending overview tile, which is encoded as soon as its last block is in
(rows of blocks written in order keep one row of pending tiles per level in memory).
Closing writes the header and all image file directories first, then the spooled tiles,
smallest overview first and full resolution last (the COG layout), and renames the result
into place, so a reader never sees a half-written file.

The descriptive tags (georeferencing, nodata, band descriptions, scales and offsets) are
the ones GDAL writes for a one-pixel template with the same settings (tiles/tiff.py).
"""

from __future__ import annotations

import os
import shutil
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import BinaryIO

import cv2
import numpy as np
import rasterio
from rasterio.io import MemoryFile
from rasterio.windows import Window

from tiles.grid import GridSpec
from tiles.tiff import (
    GDAL_METADATA,
    GEO_TAGS,
    IMAGE_LENGTH,
    IMAGE_WIDTH,
    LONG,
    LONG8,
    NEW_SUBFILE_TYPE,
    STRIP_TAGS,
    SUBFILE_MASK,
    SUBFILE_REDUCED,
    TILE_BYTE_COUNTS,
    TILE_LENGTH,
    TILE_OFFSETS,
    TILE_WIDTH,
    Tag,
    Tags,
    TileCodec,
    header_bytes,
    ifd_bytes,
    ifd_size,
    read_ifds,
    tag_value,
)

COG_BLOCK = 512
CLASSIC_TIFF_LIMIT = 2**32 - 1


def overview_factors(width: int, height: int, block: int = COG_BLOCK) -> list[int]:
    """Factors 2, 4, … until the reduced raster fits in one block (GDAL's own rule)."""
    factors, factor = [], 2
    while max(width, height) > block * factor // 2:
        factors.append(factor)
        factor *= 2
    return factors


def _template_tags(
    grid: GridSpec,
    count: int,
    dtype: np.dtype,
    nodata: float | None,
    descriptions: Sequence[str],
    scales: Sequence[float] | None,
    offsets: Sequence[float] | None,
    with_mask: bool,
) -> tuple[Tags, Tags | None]:
    """The tags GDAL writes for a one-pixel tiled ZSTD GeoTIFF with these settings: those
    of the image directory and of its internal mask's (None without a mask)."""
    profile = dict(
        driver="GTiff",
        width=1,
        height=1,
        count=count,
        dtype=dtype,
        crs=grid.crs,
        transform=grid.transform,
        nodata=nodata,
        tiled=True,
        blockxsize=COG_BLOCK,
        blockysize=COG_BLOCK,
        compress="ZSTD",
        predictor=3 if np.issubdtype(dtype, np.floating) else 2,
        interleave="pixel",
        # GDAL's default would declare a 4th byte band alpha (a NIR band is not)
        photometric="RGB" if count == 3 and dtype == np.uint8 else "MINISBLACK",
    )
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True), MemoryFile() as memfile:
        with memfile.open(**profile) as ds:
            for b, text in enumerate(descriptions, start=1):
                ds.set_band_description(b, text)
            if scales is not None:
                ds.scales = tuple(scales)
            if offsets is not None:
                ds.offsets = tuple(offsets)
            if with_mask:
                ds.write_mask(np.full((1, 1), 255, np.uint8))
        ifds = read_ifds(memfile.read())
    image = ifds[0]
    mask = next((t for t in ifds[1:] if SUBFILE_MASK & tag_value(t, NEW_SUBFILE_TYPE)), None)
    if with_mask and mask is None:
        raise RuntimeError("GDAL wrote no internal mask for the COG template")
    layout = {NEW_SUBFILE_TYPE, IMAGE_WIDTH, IMAGE_LENGTH, TILE_OFFSETS, TILE_BYTE_COUNTS}
    layout |= set(STRIP_TAGS)
    image = {c: t for c, t in image.items() if c not in layout}
    if mask is not None:
        mask = {c: t for c, t in mask.items() if c not in layout}
    return image, mask


def _reduce(data: np.ndarray, factor: int, average: bool) -> np.ndarray:
    """(bands, rows, cols) reduced by `factor` (sizes rounded up): area mean or subsample."""
    if not average:
        return data[:, ::factor, ::factor]
    rows, cols = -(-data.shape[1] // factor), -(-data.shape[2] // factor)
    return np.stack(
        [cv2.resize(band, (cols, rows), interpolation=cv2.INTER_AREA) for band in data]
    ).astype(data.dtype, copy=False)


@dataclass
class _Level:
    """One resolution level: its size in pixels and tiles, and where its tiles were spooled."""

    factor: int
    width: int
    height: int
    with_mask: bool
    spool: BinaryIO
    across: int = 0
    down: int = 0
    offsets: np.ndarray = field(init=False)
    sizes: np.ndarray = field(init=False)
    mask_offsets: np.ndarray = field(init=False)
    mask_sizes: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.across = -(-self.width // COG_BLOCK)
        self.down = -(-self.height // COG_BLOCK)
        n = self.across * self.down
        self.offsets, self.sizes = np.zeros(n, np.uint64), np.zeros(n, np.uint64)
        self.mask_offsets = np.zeros(n if self.with_mask else 0, np.uint64)
        self.mask_sizes = np.zeros_like(self.mask_offsets)

    def store(self, kind: str, index: int, data: bytes) -> None:
        """Append one encoded tile to the spool; `kind` is "image" or "mask"."""
        mask = kind == "mask"
        offsets = self.mask_offsets if mask else self.offsets
        sizes = self.mask_sizes if mask else self.sizes
        offsets[index] = self.spool.tell()
        sizes[index] = len(data)
        self.spool.write(data)


@dataclass
class _PendingTile:
    """An overview tile still waiting for some of the blocks that reduce into it."""

    data: np.ndarray
    valid: np.ndarray | None
    remaining: int


class CogWriter:
    """Context manager writing a `count`-band raster on `grid` to a COG at `path`.

    `scales`/`offsets` state how stored numbers map to values (value = stored·scale + offset);
    `with_mask` stores a validity mask (for imagery without a nodata value); overviews are
    area means when `average_overviews` (imagery), else every factor-th pixel (nodata-safe).
    Tiles are 512 px, pixel-interleaved (one tile holds every band: readers of feature stacks
    want them all), ZSTD with a predictor suited to the dtype. `workers` threads encode tiles.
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
        workers: int = 2,
    ) -> None:
        self.path = Path(path)
        self.grid = grid
        self.count = count
        self.dtype = np.dtype(dtype)
        self.nodata = nodata
        self.with_mask = with_mask
        self.average = average_overviews
        self._image_tags, self._mask_tags = _template_tags(
            grid, count, self.dtype, nodata, list(descriptions or []), scales, offsets, with_mask
        )
        self._codec = TileCodec(self._image_tags)
        self._mask_codec = TileCodec(self._mask_tags) if self._mask_tags else None
        self._fill = 0 if nodata is None else nodata
        self._stem = self.path.with_name(f".{self.path.name}.{os.getpid()}")
        self._files: list[Path] = []
        self._levels = [self._level(f) for f in [1, *overview_factors(grid.width, grid.height)]]
        self._blocks_across = self._levels[0].across
        self._blocks_down = self._levels[0].down
        self._written: set[tuple[int, int]] = set()
        self._pending_tiles: dict[tuple[int, int, int], _PendingTile] = {}
        self._pool = ThreadPoolExecutor(max(1, workers), thread_name_prefix="cog")
        self._in_flight: deque[Future] = deque()
        self._max_in_flight = 2 * max(1, workers)

    def _level(self, factor: int) -> _Level:
        path = Path(f"{self._stem}.x{factor}.tiles")
        self._files.append(path)
        return _Level(
            factor,
            -(-self.grid.width // factor),
            -(-self.grid.height // factor),
            self.with_mask,
            open(path, "w+b"),  # closed in close() / abort()
        )

    def write(self, window: Window, data: np.ndarray, valid: np.ndarray | None = None) -> None:
        """Write (bands, rows, cols) `data` at a block-aligned `window`; `valid` (rows, cols).

        Windows must start on multiples of the block size (512 px) so overviews stay exact,
        cover whole blocks (or reach the raster's edge), and write each block once; a window
        may span several blocks. The arrays must not be changed after the call.
        """
        col, row = int(window.col_off), int(window.row_off)
        rows, cols = int(window.height), int(window.width)
        if col % COG_BLOCK or row % COG_BLOCK:
            raise ValueError(f"window {window} is not aligned to {COG_BLOCK}-px blocks")
        ends_inside = (row + rows < self.grid.height and rows % COG_BLOCK) or (
            col + cols < self.grid.width and cols % COG_BLOCK
        )
        if ends_inside or row + rows > self.grid.height or col + cols > self.grid.width:
            raise ValueError(f"window {window} does not cover whole blocks of the grid")
        data = np.asarray(data).astype(self.dtype, copy=False)
        if data.shape != (self.count, rows, cols):
            raise ValueError(f"data of shape {data.shape} does not fit window {window}")
        mask = None
        if self.with_mask:
            mask = np.ones((rows, cols), bool) if valid is None else np.asarray(valid, bool)
        for r in range(0, rows, COG_BLOCK):
            for c in range(0, cols, COG_BLOCK):
                part = (slice(r, r + COG_BLOCK), slice(c, c + COG_BLOCK))
                self._write_block(
                    (col + c) // COG_BLOCK,
                    (row + r) // COG_BLOCK,
                    data[(slice(None), *part)],
                    None if mask is None else mask[part],
                )

    def _write_block(self, bx: int, by: int, data: np.ndarray, mask: np.ndarray | None) -> None:
        if (bx, by) in self._written:
            raise ValueError(f"block ({bx}, {by}) was already written")
        self._written.add((bx, by))
        self._submit(0, bx, by, data, mask)
        for li, level in enumerate(self._levels[1:], start=1):
            self._reduce_into(li, level.factor, bx, by, data, mask)
        while len(self._in_flight) > self._max_in_flight:
            self._store(self._in_flight.popleft().result())

    def _reduce_into(
        self, li: int, factor: int, bx: int, by: int, data: np.ndarray, mask: np.ndarray | None
    ) -> None:
        tx, ty = bx // factor, by // factor
        key = (li, tx, ty)
        tile = self._pending_tiles.get(key)
        if tile is None:
            expected = min(factor, self._blocks_across - tx * factor) * min(
                factor, self._blocks_down - ty * factor
            )
            tile = _PendingTile(
                np.full((self.count, COG_BLOCK, COG_BLOCK), self._fill, self.dtype),
                np.zeros((COG_BLOCK, COG_BLOCK), bool) if mask is not None else None,
                expected,
            )
            self._pending_tiles[key] = tile
        reduced = _reduce(data, factor, self.average)
        ox, oy = (bx % factor) * COG_BLOCK // factor, (by % factor) * COG_BLOCK // factor
        rows, cols = reduced.shape[1:]
        tile.data[:, oy : oy + rows, ox : ox + cols] = reduced
        if mask is not None:
            tile.valid[oy : oy + rows, ox : ox + cols] = mask[::factor, ::factor]
        tile.remaining -= 1
        if tile.remaining == 0:
            del self._pending_tiles[key]
            self._submit(li, tx, ty, tile.data, tile.valid)

    def _submit(self, li: int, tx: int, ty: int, data: np.ndarray, mask: np.ndarray | None) -> None:
        self._in_flight.append(self._pool.submit(self._encode, li, tx, ty, data, mask))

    def _encode(
        self, li: int, tx: int, ty: int, data: np.ndarray, mask: np.ndarray | None
    ) -> list[tuple[int, str, int, bytes]]:
        """Tiles of one block as (level, "image"|"mask", tile index, encoded bytes)."""
        level = self._levels[li]
        bands, rows, cols = data.shape
        if rows < COG_BLOCK or cols < COG_BLOCK:
            padded = np.full((bands, COG_BLOCK, COG_BLOCK), self._fill, self.dtype)
            padded[:, :rows, :cols] = data
            data = padded
        index = ty * level.across + tx
        out = [(li, "image", index, self._codec.encode(data.transpose(1, 2, 0)))]
        if mask is not None and self._mask_codec is not None:
            full = np.zeros((COG_BLOCK, COG_BLOCK), bool)
            full[: mask.shape[0], : mask.shape[1]] = mask
            out.append((li, "mask", index, self._mask_codec.encode(full)))
        return out

    def _store(self, tiles: list[tuple[int, str, int, bytes]]) -> None:
        for li, kind, index, data in tiles:
            self._levels[li].store(kind, index, data)

    def _directories(self, big: bool) -> list[Tags]:
        """Tags of every directory in file order: each level's image, then its mask."""
        offsets_type = LONG8 if big else LONG
        out = []
        for li, level in enumerate(self._levels):
            size = {
                IMAGE_WIDTH: Tag.of(LONG, [level.width]),
                IMAGE_LENGTH: Tag.of(LONG, [level.height]),
                TILE_WIDTH: Tag.of(LONG, [COG_BLOCK]),
                TILE_LENGTH: Tag.of(LONG, [COG_BLOCK]),
            }
            image = dict(self._image_tags)
            if li:
                for code in (*GEO_TAGS, GDAL_METADATA):
                    image.pop(code, None)
                image[NEW_SUBFILE_TYPE] = Tag.of(LONG, [SUBFILE_REDUCED])
            image |= size
            image[TILE_OFFSETS] = Tag.of(offsets_type, level.offsets)
            image[TILE_BYTE_COUNTS] = Tag.of(LONG, level.sizes)
            out.append(image)
            if self._mask_tags is not None:
                mask = dict(self._mask_tags) | size
                mask[NEW_SUBFILE_TYPE] = Tag.of(
                    LONG, [SUBFILE_MASK | (SUBFILE_REDUCED if li else 0)]
                )
                mask[TILE_OFFSETS] = Tag.of(offsets_type, level.mask_offsets)
                mask[TILE_BYTE_COUNTS] = Tag.of(LONG, level.mask_sizes)
                out.append(mask)
        return out

    def close(self) -> None:
        """Finish: encode what is pending, assemble the COG and move it into place."""
        staged = Path(f"{self._stem}.cog.tif")
        try:
            for (li, tx, ty), tile in list(self._pending_tiles.items()):
                self._submit(li, tx, ty, tile.data, tile.valid)  # blocks never written
            self._pending_tiles.clear()
            while self._in_flight:
                self._store(self._in_flight.popleft().result())
            spooled = [level.spool.tell() for level in self._levels]
            # directory sizes depend on tag counts only, not on the offsets filled in below
            sizes = [ifd_size(t, False) for t in self._directories(big=False)]
            big = 8 + sum(sizes) + sum(spooled) > CLASSIC_TIFF_LIMIT
            if big:
                sizes = [ifd_size(t, True) for t in self._directories(big=True)]
            header = 16 if big else 8
            # Data bases: smallest overview first, full resolution last.
            base, bases = header + sum(sizes), [0] * len(self._levels)
            for li in reversed(range(len(self._levels))):
                bases[li] = base
                base += spooled[li]
            for li, level in enumerate(self._levels):
                for offsets, counts in (
                    (level.offsets, level.sizes),
                    (level.mask_offsets, level.mask_sizes),
                ):
                    offsets += np.where(counts > 0, np.uint64(bases[li]), np.uint64(0))
            directories = self._directories(big)
            with open(staged, "wb") as out:
                out.write(header_bytes(header, big))
                at = header
                for i, (tags, size) in enumerate(zip(directories, sizes, strict=True)):
                    following = at + size if i + 1 < len(directories) else 0
                    out.write(ifd_bytes(tags, at, following, big))
                    at += size
                for li in reversed(range(len(self._levels))):
                    _copy(self._levels[li].spool, out, spooled[li])
            os.replace(staged, self.path)
        finally:
            self._pool.shutdown(cancel_futures=True)
            self._discard()
            staged.unlink(missing_ok=True)

    def abort(self) -> None:
        """Discard everything written."""
        self._pool.shutdown(cancel_futures=True)
        self._discard()

    def _discard(self) -> None:
        for level in self._levels:
            level.spool.close()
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


def _copy(src: BinaryIO, dst: BinaryIO, size: int) -> None:
    """Append the first `size` bytes of `src` to `dst` (in the kernel where it can)."""
    src.flush()
    dst.flush()
    start = dst.seek(0, os.SEEK_END)
    try:
        copied = 0
        while copied < size:
            n = os.copy_file_range(src.fileno(), dst.fileno(), size - copied, copied)
            if n == 0:
                raise OSError("short copy")
            copied += n
        dst.seek(0, os.SEEK_END)
    except (AttributeError, OSError):  # no copy_file_range here (not Linux, old kernel, …)
        dst.seek(start)
        dst.truncate()
        src.seek(0)
        shutil.copyfileobj(src, dst)
