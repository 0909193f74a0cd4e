"""The COG writer against GDAL reading its files back: pixels, masks, overviews, tags.

Data: a 1300×1100-px crop of the real Autzen ortho (so blocks cross the edge partially) in
the dtypes the service stores — uint8 imagery with a mask and averaged overviews, int8
feature stacks with nodata and scales, float32 predictions with NaN — in classic TIFF and
BigTIFF. References: the array written (full resolution), every factor-th pixel and
OpenCV area means (overviews), rio-cogeo's validator (layout).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.crs import CRS
from rasterio.enums import ColorInterp
from rasterio.windows import Window
from rio_cogeo.cogeo import cog_validate

import tiles.cog
from tiles.cog import COG_BLOCK, CogWriter, overview_factors
from tiles.grid import GridSpec

ROWS, COLS = 1100, 1300
GRID = GridSpec(CRS.from_epsg(32610), Affine(0.5, 0, 493000.0, 0, -0.5, 4878000.0), COLS, ROWS)


@pytest.fixture(scope="module")
def rgb(shared_data: Path) -> np.ndarray:
    """(3, ROWS, COLS) uint8 from the Autzen ortho."""
    with rasterio.open(shared_data / "autzen" / "autzen.jpg") as ds:
        return ds.read(window=Window(1000, 800, COLS, ROWS))


def _write(path: Path, data: np.ndarray, valid: np.ndarray | None = None, **kw) -> None:
    with CogWriter(path, GRID, data.shape[0], data.dtype, **kw) as w:
        for window, _ in GRID.blocks(COG_BLOCK):
            rows, cols = window.toslices()
            w.write(window, data[:, rows, cols], None if valid is None else valid[rows, cols])


def _valid_cog(path: Path) -> None:
    ok, errors, _ = cog_validate(str(path), quiet=True)
    assert ok, errors


@pytest.mark.parametrize("big", [False, True], ids=["classic", "bigtiff"])
def test_imagery_with_mask_reads_back_with_area_mean_overviews(
    rgb: np.ndarray, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, big: bool
) -> None:
    if big:
        monkeypatch.setattr(tiles.cog, "CLASSIC_TIFF_LIMIT", 0)
    valid = rgb.sum(axis=0) > 200  # a real, irregular mask
    path = tmp_path / "image.tif"
    _write(path, rgb, valid, with_mask=True, average_overviews=True, descriptions="RGB")
    _valid_cog(path)
    with open(path, "rb") as f:
        assert f.read(4) == (b"II+\x00" if big else b"II*\x00")
    with rasterio.open(path) as ds:
        assert (ds.crs, ds.transform, ds.shape) == (GRID.crs, GRID.transform, (ROWS, COLS))
        assert ds.block_shapes[0] == (COG_BLOCK, COG_BLOCK)
        assert ds.descriptions == ("R", "G", "B")
        np.testing.assert_array_equal(ds.read(), rgb)
        np.testing.assert_array_equal(ds.read_masks(1) > 0, valid)
        assert ds.overviews(1) == overview_factors(COLS, ROWS) == [2, 4]
    # 1300 = 2·512 + 276 and 1100 = 2·512 + 76: overview ×2 of the interior blocks is the
    # 2×2 area mean of the source; the mask is every other pixel.
    with rasterio.open(path, OVERVIEW_LEVEL=0) as ov:
        assert ov.shape == (550, 650)
        got, mask = ov.read(), ov.read_masks(1) > 0
    inner = rgb[:, :1024, :1024]
    want = np.stack([cv2.resize(b, (512, 512), interpolation=cv2.INTER_AREA) for b in inner])
    np.testing.assert_array_equal(got[:, :512, :512], want)
    np.testing.assert_array_equal(mask, valid[::2, ::2])


def test_a_fourth_imagery_band_is_data_not_alpha(rgb: np.ndarray, tmp_path: Path) -> None:
    nir = rgb.mean(axis=0).astype(np.uint8)
    nir[:, :200] = 0  # a dark stripe: alpha would mask it
    four = np.concatenate([rgb, nir[None]])
    valid = np.ones((ROWS, COLS), bool)
    valid[900:] = False
    path = tmp_path / "four.tif"
    _write(path, four, valid, with_mask=True)
    with rasterio.open(path) as ds:
        assert ColorInterp.alpha not in ds.colorinterp
        np.testing.assert_array_equal(ds.read(), four)
        np.testing.assert_array_equal(ds.dataset_mask() > 0, valid)


def test_feature_stack_keeps_nodata_scales_and_subsampled_overviews(
    rgb: np.ndarray, tmp_path: Path
) -> None:
    rng = np.random.default_rng(0)
    stack = np.concatenate([rgb.astype(np.int16) - 128, rng.integers(-127, 128, (11, ROWS, COLS))])
    stack = stack.astype(np.int8)
    stack[:, 100:300, 700:900] = -128
    names = [f"f{i}" for i in range(14)]
    path = tmp_path / "features.tif"
    scale = 1 / 127
    _write(path, stack, nodata=-128, descriptions=names, scales=[scale] * 14, offsets=[0.0] * 14)
    _valid_cog(path)
    with rasterio.open(path) as ds:
        assert ds.nodata == -128 and ds.dtypes[0] == "int8"
        assert ds.descriptions == tuple(names)
        assert ds.scales == (scale,) * 14 and ds.offsets == (0.0,) * 14
        assert ds.tags(ns="IMAGE_STRUCTURE")["COMPRESSION"] == "ZSTD"
        np.testing.assert_array_equal(ds.read(), stack)
        masked = ds.read(1, masked=True)
        assert masked.mask[100:300, 700:900].all() and not masked.mask[:100].any()
    for level, factor in enumerate([2, 4]):
        with rasterio.open(path, OVERVIEW_LEVEL=level) as ov:
            np.testing.assert_array_equal(ov.read(), stack[:, ::factor, ::factor])


def test_float_predictions_with_nan_read_back_exactly(rgb: np.ndarray, tmp_path: Path) -> None:
    cost = np.exp(rgb[:1].astype(np.float32) / 40.0)
    sigma = (rgb[1:2].astype(np.float32) - 100.0) / 7.0
    data = np.concatenate([cost, sigma, np.ones_like(cost)])
    data[:, :50, :] = np.nan
    path = tmp_path / "prediction.tif"
    _write(path, data, nodata=np.nan, descriptions=["cost", "sigma", "confidence"])
    _valid_cog(path)
    with rasterio.open(path) as ds:
        assert ds.tags(ns="IMAGE_STRUCTURE")["PREDICTOR"] == "3"
        np.testing.assert_array_equal(ds.read(), data)  # NaN == NaN here
    with rasterio.open(path, OVERVIEW_LEVEL=1) as ov:
        np.testing.assert_array_equal(ov.read(), data[:, ::4, ::4])


def test_blocks_may_arrive_in_any_order_but_only_once(rgb: np.ndarray, tmp_path: Path) -> None:
    path = tmp_path / "shuffled.tif"
    blocks = [w for w, _ in GRID.blocks(COG_BLOCK)]
    with CogWriter(path, GRID, 3, np.uint8) as w:
        for i in np.random.default_rng(1).permutation(len(blocks)):
            rows, cols = blocks[i].toslices()
            w.write(blocks[i], rgb[:, rows, cols])
        with pytest.raises(ValueError, match="already written"):
            w.write(blocks[0], rgb[:, :512, :512])
        with pytest.raises(ValueError, match="not aligned"):
            w.write(Window(5, 0, 512, 512), rgb[:, :512, 5:517])
        with pytest.raises(ValueError, match="whole blocks"):
            w.write(Window(0, 0, 300, 512), rgb[:, :512, :300])
    _valid_cog(path)
    with rasterio.open(path) as ds:
        np.testing.assert_array_equal(ds.read(), rgb)
    with rasterio.open(path, OVERVIEW_LEVEL=0) as ov:
        np.testing.assert_array_equal(ov.read(), rgb[:, ::2, ::2])


def test_a_window_may_span_several_blocks(rgb: np.ndarray, tmp_path: Path) -> None:
    path = tmp_path / "bands.tif"
    with CogWriter(path, GRID, 3, np.uint8) as w:
        for row in range(0, ROWS, 2 * COG_BLOCK):  # row bands of two blocks, full width
            rows = min(2 * COG_BLOCK, ROWS - row)
            w.write(Window(0, row, COLS, rows), rgb[:, row : row + rows])
    _valid_cog(path)
    with rasterio.open(path) as ds:
        np.testing.assert_array_equal(ds.read(), rgb)


def test_without_an_in_kernel_copy_the_spools_are_copied_by_hand(
    rgb: np.ndarray, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def unsupported(*args, **kwargs):
        raise OSError(95, "Operation not supported")

    monkeypatch.setattr(tiles.cog.os, "copy_file_range", unsupported)
    path = tmp_path / "copied.tif"
    _write(path, rgb)
    _valid_cog(path)
    with rasterio.open(path) as ds:
        np.testing.assert_array_equal(ds.read(), rgb)


def test_a_failed_write_leaves_nothing(rgb: np.ndarray, tmp_path: Path) -> None:
    path = tmp_path / "failed.tif"
    with pytest.raises(RuntimeError), CogWriter(path, GRID, 3, np.uint8) as w:
        w.write(Window(0, 0, 512, 512), rgb[:, :512, :512])
        raise RuntimeError("computation failed")
    assert list(tmp_path.iterdir()) == []
