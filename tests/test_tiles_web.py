"""Web tiles of a real scene, against GDAL's own warps and reads and against OWSLib."""

from __future__ import annotations

import math
import random
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.enums import Resampling
from rasterio.vrt import WarpedVRT
from rasterio.warp import transform_bounds
from rasterio.windows import Window

from tiles.cache import BlockCache
from tiles.errors import InvalidInput
from tiles.grid import GridSpec
from tiles.kernels import warp_nearest
from tiles.reader import RasterReader
from tiles.web import (
    SCENE_GRID_ID,
    WEB_MERCATOR,
    CogSource,
    TileOutsideTMS,
    UnsupportedTMS,
    overview_grid,
    overview_level,
    render_tile,
    scene_tms,
    tile_bounds_wgs84,
    tile_limits,
    tilejson,
    tms_for,
    wmts_capabilities,
    zoom_range,
)


@pytest.fixture(scope="module")
def autzen(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    """The Autzen ortho ingested at 1 m (UTM 10N, 1031×1367 px, overviews ×2 and ×4), imagery
    only. Returns (grid, path of the image COG)."""
    from mollsvc.service.scenes import ingest
    from tiles.ingest import InputRaster
    from tiles.store import SceneStore

    store = SceneStore(tmp_path_factory.mktemp("autzen-web"))
    scene = ingest(
        store,
        "autzen",
        [InputRaster("image", shared_data / "autzen" / "autzen.jpg")],
        features=False,
        resolution=1.0,
    )
    return scene.grid, scene.path("image")


@pytest.fixture(scope="module")
def source(autzen) -> CogSource:
    return CogSource(autzen[1], BlockCache(256 << 20))


def gdal_warp(dataset, tile, resampling=Resampling.nearest, src_transform=None):
    """GDAL's own rendering of a tile: a WarpedVRT of the dataset on the tile's grid."""
    options = {} if src_transform is None else {"src_transform": src_transform}
    with WarpedVRT(
        dataset,
        crs=tile.crs,
        transform=tile.transform,
        width=tile.mask.shape[1],
        height=tile.mask.shape[0],
        resampling=resampling,
        **options,
    ) as vrt:
        ref = vrt.read(masked=True)
    return ref.data.astype(np.float32), np.ma.getmaskarray(ref).any(axis=0)


def agreement(tile, ref_data, ref_mask) -> float:
    """Fraction of pixels where tile and reference agree: both no data, or equal values."""
    same = (tile.mask == ref_mask) & ((tile.data == ref_data).all(axis=0) | tile.mask)
    return float(same.mean())


def tiles_over_scene(tms, grid, z):
    col0, row0, col1, row1 = tile_limits(tms, grid, z)
    return [(z, x, y) for y in range(row0, row1 + 1) for x in range(col0, col1 + 1)]


def test_web_mercator_tiles_equal_gdal_warped_vrt_of_the_cog(autzen, source):
    grid, path = autzen
    _, maxzoom = zoom_range(WEB_MERCATOR, grid)
    tiles = tiles_over_scene(WEB_MERCATOR, grid, maxzoom) + tiles_over_scene(
        WEB_MERCATOR, grid, maxzoom - 1
    )
    with rasterio.open(path) as ds:
        for z, x, y in tiles:
            tile = render_tile(source, grid, WEB_MERCATOR, z, x, y)
            assert tile.data.shape == (3, 256, 256) and tile.data.dtype == np.float32
            assert agreement(tile, *gdal_warp(ds, tile)) >= 0.99, (z, x, y)
        assert any(render_tile(source, grid, WEB_MERCATOR, *t).mask.any() for t in tiles)
        retina = render_tile(source, grid, WEB_MERCATOR, *tiles[8], tile_size=512)
        assert retina.data.shape == (3, 512, 512)
        assert agreement(retina, *gdal_warp(ds, retina)) >= 0.99


def test_coarse_tiles_read_the_matching_overview_like_gdal(autzen, source):
    grid, path = autzen
    minzoom, _ = zoom_range(WEB_MERCATOR, grid)
    for z, x, y in tiles_over_scene(WEB_MERCATOR, grid, minzoom):
        tile = render_tile(source, grid, WEB_MERCATOR, z, x, y)
        left, bottom, right, top = tile.bounds
        scene_box = transform_bounds(tile.crs, grid.crs, left, bottom, right, top)
        level = overview_level(grid, (scene_box[2] - scene_box[0]) / 256)
        assert level == 1  # ~7 m tile pixels over 1 m scene pixels: the ×4 overview
        with rasterio.open(path, overview_level=level) as ds:
            ref = gdal_warp(ds, tile, src_transform=overview_grid(grid, level).transform)
        assert agreement(tile, *ref) >= 0.99, (z, x, y)


def test_bilinear_tiles_match_gdal_bilinear_inside_the_scene(autzen, source):
    grid, path = autzen
    _, maxzoom = zoom_range(WEB_MERCATOR, grid)
    with rasterio.open(path) as ds:
        for z, x, y in tiles_over_scene(WEB_MERCATOR, grid, maxzoom)[::3]:
            tile = render_tile(source, grid, WEB_MERCATOR, z, x, y, resampling="bilinear")
            ref, ref_mask = gdal_warp(ds, tile, Resampling.bilinear)
            both = ~tile.mask & ~ref_mask
            close = (np.abs(tile.data - ref) <= 1.0).all(axis=0)  # GDAL rounds to uint8
            assert not both.any() or close[both].mean() >= 0.99
            assert (tile.mask != ref_mask).mean() <= 0.01


def test_scene_grid_tiles_at_the_finest_zoom_are_the_scene_pixels(autzen, source):
    grid, path = autzen
    tms = scene_tms(grid)
    _, maxzoom = zoom_range(tms, grid)
    reader = RasterReader(path, BlockCache(64 << 20))
    for z, x, y in tiles_over_scene(tms, grid, maxzoom):
        tile = render_tile(source, grid, tms, z, x, y)
        ref = reader.read_values(Window(x * 256, y * 256, 256, 256))
        ref_mask = np.ma.getmaskarray(ref).any(axis=0)
        np.testing.assert_array_equal(tile.mask, ref_mask)
        np.testing.assert_array_equal(tile.data[:, ~ref_mask], ref.data[:, ~ref_mask])
        assert tile.transform == grid.transform @ Affine.translation(x * 256, y * 256)


def test_scene_grid_tiles_one_zoom_out_are_the_first_overview(autzen, source):
    grid, path = autzen
    tms = scene_tms(grid)
    _, maxzoom = zoom_range(tms, grid)
    with rasterio.open(path, overview_level=0) as ds:
        for z, x, y in tiles_over_scene(tms, grid, maxzoom - 1):
            tile = render_tile(source, grid, tms, z, x, y)
            ref = ds.read(window=Window(x * 256, y * 256, 256, 256), boundless=True, masked=True)
            ref_mask = np.ma.getmaskarray(ref).any(axis=0)
            np.testing.assert_array_equal(tile.mask, ref_mask)
            np.testing.assert_array_equal(tile.data[:, ~ref_mask], ref.data[:, ~ref_mask])


def test_scene_tms_finest_zoom_is_the_scene_grid_and_zoom_0_one_tile(autzen):
    grid, _ = autzen
    tms = tms_for(SCENE_GRID_ID, grid)
    assert tms.id == SCENE_GRID_ID and tms.rasterio_crs == grid.crs
    assert zoom_range(tms, grid) == (tms.minzoom, tms.maxzoom) == (0, 3)  # 1367 px ≤ 256·2³
    finest = tms.matrix(tms.maxzoom)
    assert finest.cellSize == grid.resolution
    assert (finest.matrixWidth, finest.matrixHeight) == (5, 6)  # ⌈1031/256⌉, ⌈1367/256⌉
    assert tuple(tms.xy_bounds(0, 0, 3))[::3] == (grid.bounds[0], grid.bounds[3])
    coarsest = tms.matrix(0)
    assert coarsest.cellSize == 8 * grid.resolution
    assert (coarsest.matrixWidth, coarsest.matrixHeight) == (1, 1)


def test_web_mercator_zoom_range_is_native_to_one_tile(autzen):
    grid, _ = autzen
    minzoom, maxzoom = zoom_range(WEB_MERCATOR, grid)
    left, bottom, right, top = transform_bounds(grid.crs, "EPSG:3857", *grid.bounds)
    scene_res = min((right - left) / grid.width, (top - bottom) / grid.height)
    assert WEB_MERCATOR.matrix(maxzoom).cellSize <= scene_res
    assert WEB_MERCATOR.matrix(maxzoom - 1).cellSize > scene_res
    span = lambda z: WEB_MERCATOR.matrix(z).cellSize * 256  # noqa: E731
    assert span(minzoom) >= max(right - left, top - bottom) > span(minzoom + 1)
    assert (minzoom, maxzoom) == (14, 17)


def test_tiles_outside_the_tms_raise(autzen, source):
    grid, _ = autzen
    scene = scene_tms(grid)
    for tms, z, x, y in [
        (WEB_MERCATOR, -1, 0, 0),
        (WEB_MERCATOR, 25, 0, 0),
        (WEB_MERCATOR, 3, 8, 0),
        (WEB_MERCATOR, 3, 0, -1),
        (scene, 4, 0, 0),
        (scene, 3, 5, 0),
        (scene, 0, 0, 1),
    ]:
        with pytest.raises(TileOutsideTMS, match="outside"):
            render_tile(source, grid, tms, z, x, y)


def test_tiles_inside_the_tms_away_from_the_scene_are_all_masked(autzen, source):
    grid, _ = autzen
    col0, row0, col1, row1 = tile_limits(WEB_MERCATOR, grid, 17)
    for x, y in [(0, 0), (col0 - 3, row0), (col1 + 1, row1 + 1)]:
        tile = render_tile(source, grid, WEB_MERCATOR, 17, x, y)
        assert tile.mask.all() and tile.data.shape == (3, 256, 256)
        assert not tile.data.any()
    world = render_tile(source, grid, WEB_MERCATOR, 0, 0, 0)  # the scene is under one pixel
    assert world.mask.sum() >= 256 * 256 - 1


def test_unknown_names_say_what_is_accepted(autzen, source):
    grid, _ = autzen
    with pytest.raises(UnsupportedTMS, match="WebMercatorQuad, SceneGrid"):
        tms_for("WorldCRS84Quad", grid)
    with pytest.raises(InvalidInput, match="nearest, bilinear"):
        render_tile(source, grid, WEB_MERCATOR, 17, 0, 0, resampling="cubic")


def test_overview_level_is_the_coarsest_not_coarser_than_asked():
    grid = GridSpec.from_bounds(rasterio.crs.CRS.from_epsg(32610), 0, 0, 3000, 3000, 1.0)
    # 3000 px: overviews ×2, ×4, ×8 (375 px fits a 512-px block)
    assert [overview_level(grid, r) for r in (0.5, 1.0, 1.9, 2.0, 3.9, 4.0, 7.9, 8.0, 1e6)] == [
        None,
        None,
        None,
        0,
        0,
        1,
        1,
        2,
        2,
    ]
    assert overview_grid(grid, 2).shape == (375, 375)
    assert overview_grid(grid, 2).transform == grid.transform @ Affine.scale(8)


def test_overview_reads_equal_rasterio_overview_reads(autzen):
    grid, path = autzen
    cache = BlockCache(64 << 20)
    windows = [Window(0, 0, 100, 80), Window(200, 150, 130, 170), Window(-10, 300, 60, 80)]
    for level in (None, 0, 1):
        reader = RasterReader(path, cache, overview_level=level)
        options = {} if level is None else {"overview_level": level}
        with rasterio.open(path, **options) as ds:
            assert (reader.width, reader.height, reader.transform) == (
                ds.width,
                ds.height,
                ds.transform,
            )
            assert overview_grid(grid, level).shape == (ds.height, ds.width)
            for window in windows:
                got = reader.read(window)
                ref = ds.read(window=window, boundless=True, masked=True)
                np.testing.assert_array_equal(np.ma.getmaskarray(got), np.ma.getmaskarray(ref))
                np.testing.assert_array_equal(got.filled(0), ref.filled(0))
    # every window lies in block (0, 0) of its level: one separate cache entry per level
    assert (cache.stats().entries, cache.stats().misses) == (3, 3)
    assert RasterReader(path, cache, 1).descriptions == ("red", "green", "blue")
    with pytest.raises(ValueError, match="overview levels 0–1"):
        RasterReader(path, cache, overview_level=2)


def test_tile_bounds_wgs84_equal_morecantile_geographic_bounds():
    for z, x, y in [(0, 0, 0), (5, 3, 11), (17, 20727, 47631)]:
        np.testing.assert_allclose(
            tile_bounds_wgs84(WEB_MERCATOR, z, x, y), tuple(WEB_MERCATOR.bounds(x, y, z)), atol=1e-9
        )


def test_tilejson_describes_the_scene_in_web_mercator(autzen):
    grid, _ = autzen
    doc = tilejson("autzen", "https://h/tiles/{z}/{x}/{y}.png", grid, WEB_MERCATOR)
    assert doc["tilejson"] == "3.0.0" and doc["tileSize"] == 256 and doc["scheme"] == "xyz"
    assert (doc["minzoom"], doc["maxzoom"]) == zoom_range(WEB_MERCATOR, grid)
    west, south, east, north = doc["bounds"]
    ref = transform_bounds(grid.crs, "EPSG:4326", *grid.bounds)
    np.testing.assert_allclose(doc["bounds"], ref, atol=1e-5)
    assert -180 <= west < east <= 180 and -90 <= south < north <= 90
    lon, lat, zoom = doc["center"]
    assert west < lon < east and south < lat < north
    assert doc["minzoom"] <= zoom <= doc["maxzoom"]
    with pytest.raises(UnsupportedTMS, match="WebMercatorQuad only"):
        tilejson("autzen", "https://h/{z}/{x}/{y}", grid, scene_tms(grid))


@pytest.mark.parametrize("name", ["WebMercatorQuad", "SceneGrid"])
def test_wmts_capabilities_parse_with_owslib_and_list_only_real_zooms(autzen, name):
    from owslib.wmts import WebMapTileService

    grid, _ = autzen
    tms = tms_for(name, grid)
    template = "https://h/scenes/autzen/tiles/" + name + "/{TileMatrix}/{TileCol}/{TileRow}.png"
    layers = [("image", "Autzen imagery", template), ("cost", "Cost", template + "?layer=cost")]
    xml = wmts_capabilities("mollsvc autzen", layers, tms, grid)
    wmts = WebMapTileService(url=None, xml=xml.encode())
    assert wmts.identification.title == "mollsvc autzen"
    assert sorted(wmts.contents) == ["cost", "image"]
    minzoom, maxzoom = zoom_range(tms, grid)
    zooms = [str(z) for z in range(minzoom, maxzoom + 1)]
    matrices = wmts.tilematrixsets[tms.id].tilematrix
    assert list(matrices) == zooms
    for z in zooms:
        assert matrices[z].matrixwidth == tms.matrix(int(z)).matrixWidth
        assert matrices[z].topleftcorner == tuple(tms.xy_bounds(0, 0, int(z)))[::3]
    layer = wmts.contents["image"]
    west, south, east, north = layer.boundingBoxWGS84
    ref = transform_bounds(grid.crs, "EPSG:4326", *grid.bounds)
    np.testing.assert_allclose((west, south, east, north), ref, atol=1e-5)
    limits = layer.tilematrixsetlinks[tms.id].tilematrixlimits
    assert list(limits) == zooms
    col0, row0, col1, row1 = tile_limits(tms, grid, maxzoom)
    top = limits[str(maxzoom)]
    assert (top.mintilecol, top.mintilerow, top.maxtilecol, top.maxtilerow) == (
        col0,
        row0,
        col1,
        row1,
    )
    assert layer.resourceURLs[0]["template"] == template
    assert layer.resourceURLs[0]["format"] == "image/png"


def test_concurrent_rendering_equals_serial(autzen):
    grid, path = autzen
    scene = scene_tms(grid)
    jobs = []
    for tms in (WEB_MERCATOR, scene):
        minzoom, maxzoom = zoom_range(tms, grid)
        for z in range(minzoom, maxzoom + 1):
            jobs += [(tms, *t) for t in tiles_over_scene(tms, grid, z)]
    jobs = (jobs * math.ceil(200 / len(jobs)))[:200]
    random.Random(0).shuffle(jobs)
    methods = ["nearest", "bilinear"]

    def render(i, source):
        tms, z, x, y = jobs[i]
        return render_tile(source, grid, tms, z, x, y, resampling=methods[i % 2])

    serial_source = CogSource(path, BlockCache(256 << 20))
    serial = [render(i, serial_source) for i in range(len(jobs))]
    shared = CogSource(path, BlockCache(4 << 20))  # small: blocks are evicted and reloaded
    with ThreadPoolExecutor(8) as pool:
        threaded = list(pool.map(lambda i: render(i, shared), range(len(jobs))))
    for a, b in zip(serial, threaded, strict=True):
        np.testing.assert_array_equal(a.mask, b.mask)
        np.testing.assert_array_equal(a.data, b.data)
    assert shared.cache.stats().evictions > 0


def test_warp_kernel_gathers_the_pixel_under_each_position_and_masks_the_rest():
    rng = np.random.default_rng(3)
    values = rng.integers(0, 256, (3, 40, 50), dtype=np.uint8)
    missing = np.zeros(values.shape, bool)
    missing[1, 7, 9] = True  # one band missing masks the pixel in every band
    size, control = 32, 5
    # an affine map from tile pixel (i, j) to source (col, row), given at the control pixels
    at = np.linspace(0, size - 1, control)
    jj, ii = np.meshgrid(at, at)
    cols, rows = 3.2137 + 1.3071 * jj + 0.1013 * ii, -2.4917 + 1.1093 * ii + 0.0517 * jj
    cols[0, 0] = np.nan  # a failed transform: the control cell it spans has no positions
    data, mask = warp_nearest(values, missing, cols, rows, size)

    j, i = np.meshgrid(np.arange(size), np.arange(size))
    col, row = 3.2137 + 1.3071 * j + 0.1013 * i, -2.4917 + 1.1093 * i + 0.0517 * j
    c, r = np.floor(col).astype(int), np.floor(row).astype(int)
    inside = (c >= 0) & (c < 50) & (r >= 0) & (r < 40)
    step = (control - 1) / (size - 1)
    expected_mask = ~inside | ((i * step < 1) & (j * step < 1))
    expected_mask[inside] |= missing.any(axis=0)[r[inside], c[inside]]
    expected = np.where(expected_mask, 0, values[:, r.clip(0, 39), c.clip(0, 49)])
    # positions within rounding of a pixel edge may fall either side
    clear = (np.abs(col - np.round(col)) > 1e-9) & (np.abs(row - np.round(row)) > 1e-9)
    assert clear.mean() > 0.99 and expected_mask[clear].sum() > 100
    np.testing.assert_array_equal(mask[clear], expected_mask[clear])
    np.testing.assert_array_equal(data[:, clear], expected[:, clear])
