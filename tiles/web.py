"""Web tiles of a scene: tile matrix sets, zoom ranges, tile rendering, TileJSON and WMTS.

Two tile matrix sets (morecantile): `WebMercatorQuad`, and `SceneGrid`, a quadtree in the
scene's own CRS whose finest zoom is the scene grid itself (256-px tiles aligned with scene
pixels, origin at the scene's upper-left corner) and whose zoom 0 is one tile covering the
scene. A tile is rendered from the COG overview level matching its resolution and warped
with GDAL (`rasterio.warp.reproject`, which releases the GIL); every function here is pure
(no HTTP, no files but the COG reads done by the given source) and thread-safe.

Frames: tile bounds are (left, bottom, right, top) in the TMS CRS (x = easting first);
windows are rasterio `Window`s (col_off, row_off, width, height) on an overview level's grid.
"""

from __future__ import annotations

import math
import threading
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import morecantile
import numpy as np
from affine import Affine
from pyproj import CRS as ProjCRS
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.transform import from_bounds
from rasterio.warp import reproject
from rasterio.windows import Window

from tiles.cache import BlockCache
from tiles.cog import overview_factors
from tiles.errors import InvalidInput, TilesError
from tiles.grid import GridSpec, crs_text, transform_xy
from tiles.kernels import warp_nearest
from tiles.reader import RasterReader

TILE_SIZE = 256
WEB_MERCATOR_ID = "WebMercatorQuad"
SCENE_GRID_ID = "SceneGrid"
TMS_NAMES = (WEB_MERCATOR_ID, SCENE_GRID_ID)
RESAMPLING = {"nearest": Resampling.nearest, "bilinear": Resampling.bilinear}
WGS84 = CRS.from_epsg(4326)
# OGC standardized rendering pixel size (m), for scale denominators
OGC_PIXEL_M = 0.00028
# source pixels read beyond a tile's footprint, for bilinear neighbours and densify error
MARGIN_PX = 2
# points per edge when transforming a rectangle between CRSs
DENSIFY = 21
# control points per tile side for the nearest-neighbour warp
CONTROL = 17
# relative tolerance when comparing resolutions (they agree to float rounding when equal)
RES_EPS = 1e-6

WEB_MERCATOR = morecantile.tms.get(WEB_MERCATOR_ID)

Source = Callable[[int | None, Window], np.ma.MaskedArray]
"""Reads (bands, rows, cols) values of `window` on the grid of an overview level (None =
full resolution), masked where there is no data; must accept empty windows. Values are
float32, or uint8 (8-bit imagery as stored, which nearest-neighbour tiles keep as it is)."""


class TileOutsideTMS(TilesError):
    """A z/x/y outside the tile matrix set's zoom levels or matrix limits."""


class UnsupportedTMS(TilesError):
    """A tile matrix set name that is not served, or one a format does not support."""


@dataclass(frozen=True)
class TileData:
    """One rendered tile: `data` (bands, rows, cols) float32 (uint8 from a uint8 source with
    nearest resampling), 0 where `mask` (rows, cols) is True (no data); `bounds` (left,
    bottom, right, top) in `crs`, the TMS CRS."""

    data: np.ndarray
    mask: np.ndarray
    bounds: tuple[float, float, float, float]
    crs: CRS

    @property
    def transform(self) -> Affine:
        """Pixel → TMS CRS transform of the tile."""
        rows, cols = self.mask.shape
        return from_bounds(*self.bounds, cols, rows)


def overview_grid(grid: GridSpec, level: int | None) -> GridSpec:
    """The grid of an overview level of a scene COG (None = the scene grid itself).

    Level i reduces by the factor 2^(i+1), sizes rounded up (tiles.cog writes each level as
    exact block reductions, so its pixels lie on the scene lattice; GDAL reports a transform
    stretched to the full raster's extent instead, off by up to half a pixel at the far edge).
    """
    if level is None:
        return grid
    factors = overview_factors(grid.width, grid.height)
    if not 0 <= level < len(factors):
        raise ValueError(f"scene has overview levels 0–{len(factors) - 1}, not {level}")
    return grid.coarsened(factors[level])


def overview_level(grid: GridSpec, resolution: float) -> int | None:
    """The overview level to read for output pixels of `resolution` metres (scene CRS).

    The coarsest level whose pixels are still at least as fine as `resolution` (GDAL's rule:
    no detail is lost, and no more is read than needed); None (full resolution) when even
    the first overview is coarser.
    """
    level = None
    for i, factor in enumerate(overview_factors(grid.width, grid.height)):
        if grid.resolution * factor <= resolution * (1 + RES_EPS):
            level = i
    return level


class CogSource:
    """A `Source` reading physical values (float32) of `bands` (0-based, default all) of one
    scene COG at any overview level through the block cache; thread-safe. With `stored`, a
    uint8 COG whose values are its stored numbers (8-bit imagery) is read as uint8 instead:
    no float copy to make, warp and round back.

    Keep one per layer and reuse it: each level's reader pools its open file handles.
    """

    def __init__(
        self,
        path: str | Path,
        cache: BlockCache,
        bands: Sequence[int] | None = None,
        stored: bool = False,
    ) -> None:
        self.path = Path(path)
        self.cache = cache
        self.bands = list(bands) if bands is not None else None
        self._readers: dict[int | None, RasterReader] = {}
        self._lock = threading.Lock()
        full = self.reader(None)
        self.stored = (
            stored
            and full.dtype == np.uint8
            and all(
                full.scales[b] == 1 and full.offsets[b] == 0
                for b in (self.bands if self.bands is not None else range(full.count))
            )
        )

    def reader(self, level: int | None) -> RasterReader:
        """The reader of one overview level (None = full resolution)."""
        with self._lock:
            reader = self._readers.get(level)
            if reader is None:
                reader = self._readers[level] = RasterReader(self.path, self.cache, level)
            return reader

    def __call__(self, level: int | None, window: Window) -> np.ma.MaskedArray:
        if self.stored:
            return self.reader(level).read(window, self.bands)
        return self.reader(level).read_values(window, self.bands)

    def close(self) -> None:
        with self._lock:
            for reader in self._readers.values():
                reader.close()


def _crs_ref(crs: CRS) -> str | dict:
    """A morecantile CRS reference: the EPSG URI when there is a code, else PROJJSON."""
    epsg = crs.to_epsg()
    if epsg is not None:
        return f"http://www.opengis.net/def/crs/EPSG/0/{epsg}"
    return {"wkt": ProjCRS.from_wkt(crs.to_wkt()).to_json_dict()}


def _north_first(crs: CRS) -> bool:
    """Whether the CRS's official axis order puts northing (or latitude) first."""
    return ProjCRS.from_wkt(crs.to_wkt()).axis_info[0].direction in ("north", "south")


@lru_cache(maxsize=64)
def scene_tms(grid: GridSpec) -> morecantile.TileMatrixSet:
    """The `SceneGrid` TMS of a scene: 256-px tiles in the scene CRS, origin at the scene's
    upper-left corner; the finest zoom has the scene resolution, each coarser one halves
    it, down to zoom 0 where one tile covers the scene. Matrices span the scene only."""
    n = 0
    while TILE_SIZE << n < max(grid.width, grid.height):
        n += 1
    left, top = grid.transform.c, grid.transform.f
    origin = [top, left] if _north_first(grid.crs) else [left, top]
    matrices = []
    for z in range(n + 1):
        factor = 2 ** (n - z)
        cell = grid.resolution * factor
        span = TILE_SIZE * factor
        matrices.append(
            {
                "id": str(z),
                "scaleDenominator": cell / OGC_PIXEL_M,
                "cellSize": cell,
                "cornerOfOrigin": "topLeft",
                "pointOfOrigin": origin,
                "tileWidth": TILE_SIZE,
                "tileHeight": TILE_SIZE,
                "matrixWidth": -(-grid.width // span),
                "matrixHeight": -(-grid.height // span),
            }
        )
    return morecantile.TileMatrixSet(
        id=SCENE_GRID_ID,
        title=f"Scene grid ({grid.crs.to_string()}, {grid.resolution:g} m)",
        crs=_crs_ref(grid.crs),
        tileMatrices=matrices,
    )


def tms_for(name: str, grid: GridSpec) -> morecantile.TileMatrixSet:
    """The TMS called `name` for a scene: 'WebMercatorQuad' or 'SceneGrid'."""
    if name == WEB_MERCATOR_ID:
        return WEB_MERCATOR
    if name == SCENE_GRID_ID:
        return scene_tms(grid)
    raise UnsupportedTMS(f"unknown tile matrix set {name!r}; accepted: {', '.join(TMS_NAMES)}")


def _densified(
    bounds: tuple[float, float, float, float], src: CRS | str, dst: CRS | str
) -> tuple[np.ndarray, np.ndarray]:
    """Points along the edges of a rectangle in `src`, transformed to `dst`, finite ones only."""
    left, bottom, right, top = bounds
    t = np.linspace(0.0, 1.0, DENSIFY)
    xs = np.concatenate([left + (right - left) * t, np.full(DENSIFY, right)])
    xs = np.concatenate([xs, right - (right - left) * t, np.full(DENSIFY, left)])
    ys = np.concatenate([np.full(DENSIFY, top), top - (top - bottom) * t])
    ys = np.concatenate([ys, np.full(DENSIFY, bottom), bottom + (top - bottom) * t])
    tx, ty = transform_xy(xs, ys, src, dst)
    ok = np.isfinite(tx) & np.isfinite(ty)
    return tx[ok], ty[ok]


def _bbox(xs: np.ndarray, ys: np.ndarray) -> tuple[float, float, float, float] | None:
    if xs.size == 0:
        return None
    return float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())


def scene_footprint(grid: GridSpec, crs: CRS) -> tuple[float, float, float, float]:
    """Bounds (left, bottom, right, top) of the scene in `crs` (densified edges)."""
    box = _footprint(grid, crs_text(crs))
    if box is None:
        raise InvalidInput(f"the scene cannot be expressed in {crs.to_string()}")
    return box


@lru_cache(maxsize=256)
def _footprint(grid: GridSpec, crs: str) -> tuple[float, float, float, float] | None:
    # keyed by the CRS's remembered WKT: a CRS object's own hash exports it anew each time
    return _bbox(*_densified(grid.bounds, grid.crs, crs))


def scene_bounds_wgs84(grid: GridSpec) -> tuple[float, float, float, float]:
    """(west, south, east, north) of the scene in degrees, WGS84."""
    return scene_footprint(grid, WGS84)


def tile_bounds_wgs84(
    tms: morecantile.TileMatrixSet, z: int, x: int, y: int
) -> tuple[float, float, float, float]:
    """(west, south, east, north) of tile z/x/y in degrees, WGS84 (densified edges)."""
    _check_tile(tms, z, x, y)
    box = _bbox(*_densified(tuple(tms.xy_bounds(x, y, z)), tms.rasterio_crs, WGS84))
    if box is None:
        raise TileOutsideTMS(f"tile {z}/{x}/{y} of {tms.id} has no WGS84 bounds")
    return box


def zoom_range(tms: morecantile.TileMatrixSet, grid: GridSpec) -> tuple[int, int]:
    """(minzoom, maxzoom) of a scene in `tms`: maxzoom is the first zoom whose resolution is
    at least the scene's (native); minzoom the finest zoom whose tile spans the whole scene."""
    left, bottom, right, top = scene_footprint(grid, tms.rasterio_crs)
    scene_res = min((right - left) / grid.width, (top - bottom) / grid.height)
    extent = max(right - left, top - bottom)
    zooms = range(tms.minzoom, tms.maxzoom + 1)
    maxzoom = next(
        (z for z in zooms if tms.matrix(z).cellSize <= scene_res * (1 + RES_EPS)), tms.maxzoom
    )
    minzoom = max(
        (
            z
            for z in zooms
            if z <= maxzoom
            and tms.matrix(z).cellSize * tms.matrix(z).tileWidth >= extent * (1 - RES_EPS)
        ),
        default=tms.minzoom,
    )
    return minzoom, maxzoom


def tile_limits(
    tms: morecantile.TileMatrixSet, grid: GridSpec, z: int
) -> tuple[int, int, int, int]:
    """(min_col, min_row, max_col, max_row), inclusive, of the tiles at zoom `z` that
    overlap the scene (clipped to the matrix)."""
    _check_tile(tms, z, 0, 0)
    matrix = tms.matrix(z)
    origin = tms.xy_bounds(0, 0, z)
    ox, oy = origin.left, origin.top
    span_x, span_y = origin.right - origin.left, origin.top - origin.bottom
    left, bottom, right, top = scene_footprint(grid, tms.rasterio_crs)
    col0 = math.floor((left - ox) / span_x + RES_EPS)
    col1 = math.ceil((right - ox) / span_x - RES_EPS) - 1
    row0 = math.floor((oy - top) / span_y + RES_EPS)
    row1 = math.ceil((oy - bottom) / span_y - RES_EPS) - 1
    return (
        max(col0, 0),
        max(row0, 0),
        min(col1, matrix.matrixWidth - 1),
        min(row1, matrix.matrixHeight - 1),
    )


def _check_tile(tms: morecantile.TileMatrixSet, z: int, x: int, y: int) -> None:
    if not tms.minzoom <= z <= tms.maxzoom:
        raise TileOutsideTMS(f"zoom {z} is outside {tms.id}: zooms {tms.minzoom}–{tms.maxzoom}")
    matrix = tms.matrix(z)
    if not (0 <= x < matrix.matrixWidth and 0 <= y < matrix.matrixHeight):
        raise TileOutsideTMS(
            f"tile {z}/{x}/{y} is outside {tms.id}: at zoom {z}, x is 0–{matrix.matrixWidth - 1}"
            f" and y is 0–{matrix.matrixHeight - 1}"
        )


def _masked_tile(
    source: Source, bounds: tuple[float, float, float, float], crs: CRS, size: int
) -> TileData:
    empty = source(None, Window(0, 0, 0, 0))
    return TileData(
        np.zeros((empty.shape[0], size, size), _tile_dtype(empty.dtype)),
        np.ones((size, size), bool),
        bounds,
        crs,
    )


def _tile_dtype(dtype: np.dtype) -> np.dtype:
    """The dtype of tile data from source values of `dtype`: uint8 stays, the rest float32."""
    return np.dtype(np.uint8) if dtype == np.uint8 else np.dtype(np.float32)


def _aligned_window(
    bounds: tuple[float, float, float, float], grid: GridSpec, size: int
) -> Window | None:
    """The window of `grid` a tile of `size` px covers when its pixels are the grid's own."""
    left, _, right, top = bounds
    res = grid.resolution
    col = (left - grid.transform.c) / res
    row = (grid.transform.f - top) / res
    if abs((right - left) / size / res - 1) > RES_EPS:
        return None
    if abs(col - round(col)) > RES_EPS or abs(row - round(row)) > RES_EPS:
        return None
    return Window(round(col), round(row), size, size)


def render_tile(
    source: Source,
    grid: GridSpec,
    tms: morecantile.TileMatrixSet,
    z: int,
    x: int,
    y: int,
    *,
    resampling: str = "nearest",
    tile_size: int = TILE_SIZE,
) -> TileData:
    """Tile z/x/y of `tms` rendered at `tile_size` px from a scene on `grid`.

    Reads the overview level matching the tile's resolution, only around the tile, and
    warps it into the tile (nearest: `tiles.kernels.warp_nearest`; other methods: GDAL).
    Bilinear weights are renormalised over valid source pixels; a tile pixel has data where
    at least half of its resampling weight does (for nearest: where its source pixel does).
    Raises TileOutsideTMS for z/x/y outside the TMS; a tile inside the TMS that misses the
    scene comes back all masked.
    """
    try:
        method = RESAMPLING[resampling]
    except KeyError:
        raise InvalidInput(
            f"unknown resampling {resampling!r}; accepted: {', '.join(RESAMPLING)}"
        ) from None
    _check_tile(tms, z, x, y)
    crs = tms.rasterio_crs
    bounds = tuple(tms.xy_bounds(x, y, z))
    left, bottom, right, top = bounds
    scene = scene_footprint(grid, crs)
    # the part of the tile over the scene (plus a margin), where transforms are well behaved
    pad = MARGIN_PX * (right - left) / tile_size
    clip = (
        max(left, scene[0] - pad),
        max(bottom, scene[1] - pad),
        min(right, scene[2] + pad),
        min(top, scene[3] + pad),
    )
    if clip[0] >= clip[2] or clip[1] >= clip[3]:
        return _masked_tile(source, bounds, crs, tile_size)
    # the remembered WKTs: CRS objects compare through GDAL each time
    same_crs = crs_text(crs) == crs_text(grid.crs)
    footprint = clip if same_crs else _bbox(*_densified(clip, crs, grid.crs))
    if footprint is None:
        return _masked_tile(source, bounds, crs, tile_size)
    # tile pixel size in scene metres, from how the clipped part maps into the scene CRS
    scale = min(
        (footprint[2] - footprint[0]) / (clip[2] - clip[0]),
        (footprint[3] - footprint[1]) / (clip[3] - clip[1]),
    )
    level = overview_level(grid, scale * (right - left) / tile_size)
    level_grid = overview_grid(grid, level)

    aligned = _aligned_window(bounds, level_grid, tile_size) if same_crs else None
    if aligned is not None:
        values = source(level, aligned)
        mask = np.ma.getmaskarray(values).any(axis=0)
        data = np.where(mask, 0, np.ma.getdata(values)).astype(_tile_dtype(values.dtype))
        return TileData(data, mask, bounds, crs)

    win = level_grid.window_for_bounds(*footprint)
    col0 = max(int(win.col_off) - MARGIN_PX, 0)
    row0 = max(int(win.row_off) - MARGIN_PX, 0)
    col1 = min(int(win.col_off + win.width) + MARGIN_PX, level_grid.width)
    row1 = min(int(win.row_off + win.height) + MARGIN_PX, level_grid.height)
    if col0 >= col1 or row0 >= row1:
        return _masked_tile(source, bounds, crs, tile_size)
    window = Window(col0, row0, col1 - col0, row1 - row0)
    values = source(level, window)
    data, mask = _warp(
        values, level_grid.window_transform(window), grid.crs, bounds, crs, tile_size, method
    )
    return TileData(data, mask, bounds, crs)


def _warp(
    values: np.ma.MaskedArray,
    src_transform: Affine,
    src_crs: CRS,
    bounds: tuple[float, float, float, float],
    crs: CRS,
    size: int,
    method: Resampling,
) -> tuple[np.ndarray, np.ndarray]:
    """Masked (bands, rows, cols) `values` warped onto a `size`-px square over `bounds` in
    `crs`: (data (bands, size, size) float32, 0 where no data; mask (size, size))."""
    if method == Resampling.nearest:
        return _remap_nearest(values, src_transform, src_crs, bounds, crs, size)
    bands = values.shape[0]
    # warp values premultiplied by validity plus the validity itself, with no nodata: GDAL's
    # fast kernels, and value / validity renormalises the weights over valid pixels
    valid = ~np.ma.getmaskarray(values).any(axis=0)
    stack = np.empty((bands + 1, *valid.shape), np.float32)
    stack[:bands] = np.where(valid, np.ma.getdata(values), np.float32(0))
    stack[bands] = valid
    warped = np.zeros((bands + 1, size, size), np.float32)
    reproject(
        stack,
        warped,
        src_transform=src_transform,
        src_crs=src_crs,
        dst_transform=from_bounds(*bounds, size, size),
        dst_crs=crs,
        resampling=method,
    )
    weight = warped[bands]
    mask = ~(weight >= 0.5)
    data = np.divide(warped[:bands], weight, out=np.zeros_like(warped[:bands]), where=~mask)
    return data, mask


def _remap_nearest(
    values: np.ma.MaskedArray,
    src_transform: Affine,
    src_crs: CRS,
    bounds: tuple[float, float, float, float],
    crs: CRS,
    size: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour `_warp` without GDAL: the exact CRS transform is evaluated on a
    CONTROL × CONTROL grid of tile pixel centres and interpolated linearly in between (as
    GDAL's approximate transformer does; far below a pixel of error over a tile), and one
    compiled call (`tiles.kernels.warp_nearest`, GIL released) interpolates the positions and
    gathers the source pixels (GDAL's warper holds the GIL for ~3 ms of set-up per call)."""
    left, bottom, right, top = bounds
    centres = np.linspace(0.5, size - 0.5, CONTROL) / size
    gx, gy = np.meshgrid(left + centres * (right - left), top - centres * (top - bottom))
    sx, sy = transform_xy(gx.ravel(), gy.ravel(), crs, src_crs)
    # fractional pixel positions (pixel k covers [k, k + 1)); NaN where the CRS fails
    cols = ((sx - src_transform.c) / src_transform.a).reshape(CONTROL, CONTROL)
    rows = ((sy - src_transform.f) / src_transform.e).reshape(CONTROL, CONTROL)
    raw = np.ma.getdata(values).astype(_tile_dtype(values.dtype), copy=False)
    return warp_nearest(raw, np.ma.getmaskarray(values), cols, rows, size)


def tilejson(
    name: str, tiles_url_template: str, grid: GridSpec, tms: morecantile.TileMatrixSet
) -> dict:
    """TileJSON 3.0.0 of a scene layer in WebMercatorQuad (the only TMS TileJSON can describe).

    `tiles_url_template` has {z}, {x} and {y}. Bounds are the scene's in lon/lat (WGS84);
    the centre's zoom shows the scene about 4 tiles across.
    """
    if tms.id != WEB_MERCATOR_ID:
        raise UnsupportedTMS(f"TileJSON is served for {WEB_MERCATOR_ID} only, not {tms.id}")
    missing = [k for k in ("{z}", "{x}", "{y}") if k not in tiles_url_template]
    if missing:
        raise ValueError(f"tiles URL template lacks {', '.join(missing)}: {tiles_url_template}")
    minzoom, maxzoom = zoom_range(tms, grid)
    west, south, east, north = scene_bounds_wgs84(grid)
    return {
        "tilejson": "3.0.0",
        "name": name,
        "tiles": [tiles_url_template],
        "minzoom": minzoom,
        "maxzoom": maxzoom,
        "bounds": [west, south, east, north],
        "center": [(west + east) / 2, (south + north) / 2, min(minzoom + 2, maxzoom)],
        "tileSize": TILE_SIZE,
        "scheme": "xyz",
    }


NS = {
    "": "http://www.opengis.net/wmts/1.0",
    "ows": "http://www.opengis.net/ows/1.1",
    "xlink": "http://www.w3.org/1999/xlink",
    "xsi": "http://www.w3.org/2001/XMLSchema-instance",
}
for _prefix, _uri in NS.items():
    ET.register_namespace(_prefix, _uri)
WMTS_SCHEMA = (
    "http://www.opengis.net/wmts/1.0 "
    "http://schemas.opengis.net/wmts/1.0/wmtsGetCapabilities_response.xsd"
)


def _el(parent: ET.Element, tag: str, text: str | None = None, **attrib: str) -> ET.Element:
    prefix, _, local = tag.rpartition(":")
    el = ET.SubElement(parent, f"{{{NS[prefix]}}}{local}", attrib)
    if text is not None:
        el.text = text
    return el


def _urn(crs: CRS) -> str:
    authority = crs.to_authority()
    if authority is None:
        raise UnsupportedTMS(f"WMTS needs a CRS with an authority code, not {crs.to_string()}")
    return f"urn:ogc:def:crs:{authority[0]}::{authority[1]}"


def wmts_capabilities(
    title: str,
    layers: Sequence[tuple[str, str, str]],
    tms: morecantile.TileMatrixSet,
    grid: GridSpec,
) -> str:
    """WMTS 1.0.0 Capabilities (RESTful) of a scene's layers in `tms`, as XML text.

    `layers` are (identifier, title, URL template with {TileMatrix}, {TileCol}, {TileRow})
    serving image/png. Only the scene's real zoom levels (`zoom_range`) are listed as tile
    matrices, identified by their zoom number, each with the tile limits covering the scene.
    """
    for ident, _, template in layers:
        missing = [k for k in ("{TileMatrix}", "{TileCol}", "{TileRow}") if k not in template]
        if missing:
            raise ValueError(f"layer {ident!r} URL template lacks {', '.join(missing)}")
    crs = tms.rasterio_crs
    minzoom, maxzoom = zoom_range(tms, grid)
    zooms = range(minzoom, maxzoom + 1)
    west, south, east, north = scene_bounds_wgs84(grid)

    root = ET.Element(f"{{{NS['']}}}Capabilities", {"version": "1.0.0"})
    root.set(f"{{{NS['xsi']}}}schemaLocation", WMTS_SCHEMA)
    service = _el(root, "ows:ServiceIdentification")
    _el(service, "ows:Title", title)
    _el(service, "ows:ServiceType", "OGC WMTS")
    _el(service, "ows:ServiceTypeVersion", "1.0.0")
    contents = _el(root, "Contents")
    for ident, layer_title, template in layers:
        layer = _el(contents, "Layer")
        _el(layer, "ows:Title", layer_title)
        box = _el(layer, "ows:WGS84BoundingBox", crs="urn:ogc:def:crs:OGC:2:84")
        _el(box, "ows:LowerCorner", f"{west!r} {south!r}")
        _el(box, "ows:UpperCorner", f"{east!r} {north!r}")
        _el(layer, "ows:Identifier", ident)
        style = _el(layer, "Style", isDefault="true")
        _el(style, "ows:Identifier", "default")
        _el(layer, "Format", "image/png")
        link = _el(layer, "TileMatrixSetLink")
        _el(link, "TileMatrixSet", tms.id)
        limits = _el(link, "TileMatrixSetLimits")
        for z in zooms:
            col0, row0, col1, row1 = tile_limits(tms, grid, z)
            lim = _el(limits, "TileMatrixLimits")
            _el(lim, "TileMatrix", str(z))
            _el(lim, "MinTileRow", str(row0))
            _el(lim, "MaxTileRow", str(row1))
            _el(lim, "MinTileCol", str(col0))
            _el(lim, "MaxTileCol", str(col1))
        _el(layer, "ResourceURL", format="image/png", resourceType="tile", template=template)

    tile_set = _el(contents, "TileMatrixSet")
    _el(tile_set, "ows:Identifier", tms.id)
    _el(tile_set, "ows:SupportedCRS", _urn(crs))
    north_first = _north_first(crs)
    for z in zooms:
        matrix = tms.matrix(z)
        origin = tms.xy_bounds(0, 0, z)
        corner = (origin.top, origin.left) if north_first else (origin.left, origin.top)
        el = _el(tile_set, "TileMatrix")
        _el(el, "ows:Identifier", str(z))
        _el(el, "ScaleDenominator", repr(matrix.scaleDenominator))
        _el(el, "TopLeftCorner", f"{corner[0]!r} {corner[1]!r}")
        _el(el, "TileWidth", str(matrix.tileWidth))
        _el(el, "TileHeight", str(matrix.tileHeight))
        _el(el, "MatrixWidth", str(matrix.matrixWidth))
        _el(el, "MatrixHeight", str(matrix.matrixHeight))
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode")
