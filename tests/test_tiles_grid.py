"""The scene grid against rasterio's transform and window arithmetic.

Grids use real projected coordinates (IGN Lambert-93 at 0.2 m, UTM at 0.6 m): with
northings of millions of metres, float rounding is part of what is being tested.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import rasterio
import rasterio.transform
import rasterio.windows
from affine import Affine
from rasterio.crs import CRS
from rasterio.windows import Window

from tiles.errors import InvalidInput
from tiles.grid import GridSpec, require_metric_crs

LAMBERT93 = GridSpec(
    CRS.from_epsg(2154), Affine(0.2, 0.0, 770549.8, 0.0, -0.2, 6277600.2), 252, 252
)
UTM10 = GridSpec(CRS.from_epsg(32610), Affine(0.6, 0.0, 493961.4, 0.0, -0.6, 4878793.8), 1718, 2277)
GRIDS = [LAMBERT93, UTM10]


def window_tuple(w: Window) -> tuple[int, int, int, int]:
    return int(w.col_off), int(w.row_off), int(w.width), int(w.height)


@pytest.mark.parametrize("grid", GRIDS)
def test_pixel_centres_round_trip_through_world_coordinates(grid):
    rng = np.random.default_rng(0)
    rows = rng.integers(-50, grid.height + 50, 5000)
    cols = rng.integers(-50, grid.width + 50, 5000)
    x, y = grid.rowcol_to_xy(rows, cols)
    back_rows, back_cols = grid.xy_to_rowcol(x, y)
    np.testing.assert_array_equal(back_rows, rows)
    np.testing.assert_array_equal(back_cols, cols)


@pytest.mark.parametrize("grid", GRIDS)
def test_pixel_centres_and_containing_pixels_agree_with_rasterio(grid):
    rng = np.random.default_rng(1)
    rows = rng.integers(0, grid.height, 2000)
    cols = rng.integers(0, grid.width, 2000)
    x, y = grid.rowcol_to_xy(rows, cols)
    rx, ry = rasterio.transform.xy(grid.transform, rows, cols, offset="center")
    np.testing.assert_allclose(x, rx, rtol=0, atol=1e-6)
    np.testing.assert_allclose(y, ry, rtol=0, atol=1e-6)
    # arbitrary points (not centres) fall in the pixel rasterio says contains them
    left, bottom, right, top = grid.bounds
    px = rng.uniform(left, right, 2000)
    py = rng.uniform(bottom, top, 2000)
    rr, rc = rasterio.transform.rowcol(grid.transform, px, py, op=math.floor)
    got_r, got_c = grid.xy_to_rowcol(px, py)
    np.testing.assert_array_equal(got_r, rr)
    np.testing.assert_array_equal(got_c, rc)
    assert grid.contains(got_r, got_c).all()


def test_contains_is_true_exactly_inside_the_grid():
    rows = np.array([-1, 0, 0, 251, 252, 10])
    cols = np.array([0, -1, 0, 251, 10, 252])
    np.testing.assert_array_equal(
        LAMBERT93.contains(rows, cols), [False, False, True, True, False, False]
    )


@pytest.mark.parametrize("grid", GRIDS)
def test_window_for_bounds_of_a_pixel_aligned_window_is_that_window(grid):
    rng = np.random.default_rng(2)
    for _ in range(300):
        col, row = int(rng.integers(-20, grid.width)), int(rng.integers(-20, grid.height))
        w, h = int(rng.integers(1, 300)), int(rng.integers(1, 300))
        window = Window(col, row, w, h)
        bounds = grid.window_grid(window).bounds
        assert window_tuple(grid.window_for_bounds(*bounds)) == (col, row, w, h), bounds


@pytest.mark.parametrize("grid", GRIDS)
def test_window_for_bounds_snaps_outward_like_rasterio_from_bounds(grid):
    rng = np.random.default_rng(3)
    left0, _, _, top0 = grid.bounds
    res = grid.resolution
    for _ in range(300):
        # corners a third of a pixel or more away from pixel edges, so snapping is unambiguous
        c0, r0 = rng.integers(0, 200, 2)
        c1, r1 = c0 + rng.integers(1, 100), r0 + rng.integers(1, 100)
        f = rng.uniform(0.3, 0.7, 4)
        left, right = left0 + (c0 + f[0]) * res, left0 + (c1 + f[1]) * res
        top, bottom = top0 - (r0 + f[2]) * res, top0 - (r1 + f[3]) * res
        ref = rasterio.windows.from_bounds(left, bottom, right, top, grid.transform)
        col_off, row_off = math.floor(ref.col_off), math.floor(ref.row_off)
        expected = (
            col_off,
            row_off,
            math.ceil(ref.col_off + ref.width) - col_off,
            math.ceil(ref.row_off + ref.height) - row_off,
        )
        assert window_tuple(grid.window_for_bounds(left, bottom, right, top)) == expected
        assert expected == (c0, r0, c1 - c0 + 1, r1 - r0 + 1)


@pytest.mark.parametrize(("size", "halo"), [(512, 0), (512, 7), (100, 13)])
def test_blocks_cover_every_pixel_exactly_once_and_halos_grow_each_core(size, halo):
    grid = UTM10
    count = np.zeros(grid.shape, np.int32)
    for core, haloed in grid.blocks(size, halo):
        c, r, w, h = window_tuple(core)
        assert 0 < w <= size and 0 < h <= size
        assert c % size == 0 and r % size == 0
        count[r : r + h, c : c + w] += 1
        assert window_tuple(haloed) == (c - halo, r - halo, w + 2 * halo, h + 2 * halo)
    np.testing.assert_array_equal(count, 1)


def test_blocks_are_the_512_tiles_of_a_cog_layout():
    blocks = [window_tuple(core) for core, _ in UTM10.blocks(512)]
    assert len(blocks) == math.ceil(1718 / 512) * math.ceil(2277 / 512)
    assert blocks[0] == (0, 0, 512, 512)
    assert blocks[-1] == (1536, 2048, 1718 - 1536, 2277 - 2048)


@pytest.mark.parametrize("grid", GRIDS)
def test_to_dict_from_dict_round_trips_through_json(grid):
    again = GridSpec.from_dict(json.loads(json.dumps(grid.to_dict())))
    assert again == grid
    assert again.crs.to_epsg() == grid.crs.to_epsg()
    assert again.transform == grid.transform and again.shape == grid.shape


def test_window_grid_has_the_windows_transform_and_shape():
    sub = LAMBERT93.window_grid(Window(10, 20, 30, 40))
    assert sub.shape == (40, 30)
    assert sub.transform == rasterio.windows.transform(Window(10, 20, 30, 40), LAMBERT93.transform)
    assert sub.bounds == pytest.approx(
        rasterio.windows.bounds(Window(10, 20, 30, 40), LAMBERT93.transform), abs=1e-6
    )


def test_from_bounds_of_a_real_rasters_bounds_at_its_nominal_resolution_is_its_grid(shared_data):
    with rasterio.open(shared_data / "ign_montpellier" / "ortho_rgb_0p2m.tif") as ds:
        assert ds.res == pytest.approx((0.2, 0.2), abs=1e-11)  # stored as 0.19999999999963
        grid = GridSpec.from_bounds(ds.crs, *ds.bounds, resolution=0.2)
        assert grid.shape == (ds.height, ds.width)
        assert grid.transform.almost_equals(ds.transform, precision=1e-6)


@pytest.mark.parametrize("grid", GRIDS)
def test_from_bounds_of_pixel_aligned_bounds_has_exactly_that_shape(grid):
    for col in range(0, 200, 7):
        for row in range(0, 200, 11):
            window = Window(col, row, 37, 23)
            bounds = grid.window_grid(window).bounds
            sub = GridSpec.from_bounds(grid.crs, *bounds, resolution=grid.resolution)
            assert sub.shape == (23, 37), (window, bounds)
            assert sub.transform.almost_equals(grid.window_transform(window), precision=1e-6)


def test_from_bounds_snaps_outward_to_the_resolution_lattice():
    grid = GridSpec.from_bounds(CRS.from_epsg(32610), 100.3, 200.2, 110.1, 209.9, 2.0)
    assert grid.transform == Affine(2.0, 0.0, 100.0, 0.0, -2.0, 210.0)
    assert grid.shape == (5, 6)
    left, bottom, right, top = grid.bounds
    assert left <= 100.3 and bottom <= 200.2 and right >= 110.1 and top >= 209.9


@pytest.mark.parametrize(
    "transform",
    [Affine(1.0, 0.0, 0.0, 0.0, 1.0, 0.0), Affine(1.0, 0.2, 0.0, 0.0, -1.0, 0.0)],
    ids=["south-up", "rotated"],
)
def test_grid_rejects_transforms_that_are_not_north_up(transform):
    with pytest.raises(InvalidInput, match="north-up"):
        GridSpec(CRS.from_epsg(32610), transform, 10, 10)


def test_grid_rejects_zero_size_and_non_positive_resolution():
    with pytest.raises(InvalidInput, match="zero size"):
        GridSpec(CRS.from_epsg(32610), Affine(1.0, 0.0, 0.0, 0.0, -1.0, 0.0), 0, 10)
    with pytest.raises(InvalidInput, match="resolution"):
        GridSpec.from_bounds(CRS.from_epsg(32610), 0, 0, 10, 10, 0.0)


def test_scene_crs_must_be_projected_in_metres():
    assert require_metric_crs(CRS.from_epsg(2154)) == CRS.from_epsg(2154)
    with pytest.raises(InvalidInput, match="projected"):
        require_metric_crs(CRS.from_epsg(4326))
    with pytest.raises(InvalidInput, match="metre"):
        require_metric_crs(CRS.from_epsg(2994))  # Oregon Lambert, international feet
