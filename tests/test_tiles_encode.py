"""Tile encoders and colour maps, read back through independent decoders (OpenCV, Pillow,
numpy, GDAL)."""

from __future__ import annotations

import io
import math

import cv2
import numpy as np
import pytest
from affine import Affine
from PIL import Image
from rasterio.crs import CRS
from rasterio.io import MemoryFile

from tiles.colormaps import (
    COLORMAPS,
    NODATA_INDEX,
    UnknownColormap,
    colormap,
    colormap_index,
    colormap_lut,
    legend_png,
    rgb8,
)
from tiles.encode import (
    encode_geotiff,
    encode_npy,
    encode_png_colormap,
    encode_png_palette,
    encode_png_rgba,
    transparent_png,
)


@pytest.fixture(scope="module")
def tile():
    """A 256×256 tile: smooth bands with texture, a masked corner and a masked stripe."""
    rng = np.random.default_rng(7)
    rows, cols = np.mgrid[0:256, 0:256]
    data = np.stack([rows, cols, (rows + cols) % 256]).astype(np.float32)
    data += rng.normal(0, 3, data.shape).astype(np.float32)
    mask = np.zeros((256, 256), bool)
    mask[:40, :60] = True
    mask[200:204] = True
    return np.clip(data, 0, 255), mask


def luma(rgb: np.ndarray) -> np.ndarray:
    return rgb[..., :3].astype(float) @ [0.2126, 0.7152, 0.0722]


def test_rgba_png_decodes_to_the_same_pixels_and_alpha(tile):
    data, mask = tile
    rgb = rgb8(data)
    png = encode_png_rgba(rgb, mask)
    bgra = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert bgra.shape == (256, 256, 4)
    np.testing.assert_array_equal(bgra[..., 3], np.where(mask, 0, 255))
    np.testing.assert_array_equal(bgra[~mask][:, 2::-1], rgb.transpose(1, 2, 0)[~mask])
    pil = np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))
    np.testing.assert_array_equal(pil[..., 3], np.where(mask, 0, 255))
    np.testing.assert_array_equal(pil[~mask][:, :3], rgb.transpose(1, 2, 0)[~mask])


def test_grey_png_repeats_the_band_in_rgb(tile):
    data, mask = tile
    grey = rgb8(data[:1])
    pil = np.asarray(Image.open(io.BytesIO(encode_png_rgba(grey, mask))).convert("RGBA"))
    for channel in range(3):
        np.testing.assert_array_equal(pil[~mask][:, channel], grey[0][~mask])


def test_rgba_png_rejects_float_input(tile):
    data, mask = tile
    with pytest.raises(ValueError, match="uint8"):
        encode_png_rgba(data, mask)


@pytest.mark.parametrize("name", list(COLORMAPS))
def test_colormap_png_decodes_to_the_table_colours(tile, name):
    data, mask = tile
    cm = colormap(name)
    values = (cm.low + data[0] / 255 * (cm.high - cm.low)).astype(np.float32)
    values[100, 100] = np.nan
    png = encode_png_colormap(values, mask, name)
    decoded = Image.open(io.BytesIO(png))
    assert decoded.mode == "P" and decoded.size == (256, 256)
    rgba = np.asarray(decoded.convert("RGBA"))
    expected = colormap_lut(name)[colormap_index(name, values, mask)]
    np.testing.assert_array_equal(rgba, expected)
    assert (rgba[mask, 3] == 0).all() and rgba[100, 100, 3] == 0
    assert (rgba[~mask, 3] == 255).sum() == (~mask).sum() - 1
    cv_bgra = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(cv_bgra[~mask][:, 2::-1], expected[~mask][:, :3])


def test_palette_png_of_any_size_decodes():
    indices = np.arange(7 * 300, dtype=np.int64).reshape(7, 300) % 256
    palette = np.stack([np.arange(256)] * 3 + [np.full(256, 200)], axis=1).astype(np.uint8)
    png = encode_png_palette(indices.astype(np.uint8), palette)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(png))), indices)


def test_npy_loads_as_float16_with_nan_where_masked(tile):
    data, mask = tile
    ln_cost = np.log(16 + data)  # ln cost, the kind of value served as NPY
    loaded = np.load(io.BytesIO(encode_npy(ln_cost, mask)), allow_pickle=False)
    assert loaded.dtype == np.float16 and loaded.shape == (3, 256, 256)
    assert loaded.flags.c_contiguous
    assert np.isnan(loaded[:, mask]).all() and not np.isnan(loaded[:, ~mask]).any()
    np.testing.assert_allclose(loaded[:, ~mask], ln_cost[:, ~mask], rtol=1e-3)


def test_geotiff_reads_back_with_its_georeference_and_band_names(tile):
    data, mask = tile
    crs = CRS.from_epsg(32610)
    transform = Affine(0.5, 0, 494000.0, 0, -0.5, 4878000.0)
    tif = encode_geotiff(data, mask, crs, transform, ["cost", "sigma", "confidence"])
    with MemoryFile(tif) as mem, mem.open() as ds:
        assert ds.driver == "GTiff" and ds.crs == crs and ds.transform == transform
        assert ds.descriptions == ("cost", "sigma", "confidence")
        assert ds.dtypes == ("float32",) * 3 and math.isnan(ds.nodata)
        values = ds.read()
        masked = ds.read(masked=True)
    np.testing.assert_array_equal(values[:, ~mask], data[:, ~mask])
    assert np.isnan(values[:, mask]).all()
    np.testing.assert_array_equal(np.ma.getmaskarray(masked)[0], mask)


def test_transparent_png_is_cached_and_fully_transparent():
    png = transparent_png(256)
    assert transparent_png(256) is png
    rgba = np.asarray(Image.open(io.BytesIO(png)).convert("RGBA"))
    assert rgba.shape == (256, 256, 4) and not rgba[..., 3].any()
    assert np.asarray(Image.open(io.BytesIO(transparent_png(512)))).shape == (512, 512)


@pytest.mark.parametrize("name", list(COLORMAPS))
def test_colormap_index_is_monotone_and_spans_the_table(name):
    cm = colormap(name)
    span = cm.high - cm.low
    values = np.linspace(cm.low - 0.1 * span, cm.high + 0.1 * span, 10_001, dtype=np.float32)
    index = colormap_index(name, values)
    assert (np.diff(index.astype(int)) >= 0).all()
    assert index[0] == 0 and index[-1] == 254 and NODATA_INDEX not in index
    assert colormap_index(name, np.float32([cm.low, cm.high])).tolist() == [0, 254]
    lut = colormap_lut(name)
    assert lut.shape == (256, 4) and lut.dtype == np.uint8
    assert (lut[:255, 3] == 255).all() and lut[NODATA_INDEX, 3] == 0


@pytest.mark.parametrize("name", ["sigma", "feature"])
def test_sigma_and_feature_maps_grow_lighter_with_the_value(name):
    lightness = luma(colormap_lut(name)[:255])
    assert (np.diff(lightness) > -0.5).all()  # up to the rounding of colours to 8 bits
    assert (np.diff(lightness[::8]) > 0).all()


def test_cost_map_is_log_scaled_green_to_red_to_black():
    lut = colormap_lut("cost")
    at = lambda cost: lut[colormap_index("cost", np.float32([math.log(cost)]))[0]]  # noqa: E731
    green, lethal = at(16), at(65535)
    assert green[1] > 2 * green[0] and green[1] > 2 * green[2]
    assert tuple(lethal[:3]) == (0, 0, 0)
    mid = at(math.sqrt(16 * 65535))  # the geometric midpoint is the middle of the ramp
    assert mid[0] > 200 and mid[1] > 200 and mid[2] < 50  # yellow
    red = at(30000)
    assert red[0] > 150 and red[1] < 60 and red[2] < 60
    # along the ramp the red share rises, then everything darkens to black
    ramp = lut[:255, :3].astype(int)
    share = ramp[:, 0] / np.maximum(ramp.sum(axis=1), 1)
    assert (np.diff(share[:229]) > -0.01).all()  # up to 8-bit rounding
    assert (np.diff(share[:229:8]) > 0).all()
    assert (np.diff(ramp[229:].sum(axis=1)) <= 0).all()


def test_cost_map_spans_the_one_cost_range():
    from mollsvc.costs import LOG_COST_MAX, LOG_COST_MIN

    cm = colormap("cost")
    assert (cm.low, cm.high) == (LOG_COST_MIN, LOG_COST_MAX)


def test_confidence_map_has_two_colours():
    lut = colormap_lut("confidence")
    index = colormap_index("confidence", np.float32([0, 0.3, 0.49, 0.51, 1]))
    colours = [tuple(lut[i]) for i in index]
    assert colours[0] == colours[1] == colours[2] != colours[3] == colours[4]
    assert len({tuple(c) for c in lut[:255]}) == 2


@pytest.mark.parametrize("name", list(COLORMAPS))
def test_legend_png_decodes_to_a_bar_of_the_map(name):
    img = cv2.imdecode(np.frombuffer(legend_png(name), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (58, 300, 3)
    bar = img[29, 12:288, ::-1]  # a row through the bar, as RGB
    np.testing.assert_array_equal(bar[0], colormap_lut(name)[0, :3])
    np.testing.assert_array_equal(bar[-1], colormap_lut(name)[254, :3])
    assert (img[40:] < 128).any()  # tick labels drawn under the bar


def test_unknown_colormaps_say_what_is_accepted():
    with pytest.raises(UnknownColormap, match="cost, sigma, confidence, feature, rgb"):
        colormap_lut("jet")
    with pytest.raises(UnknownColormap, match="no colour table"):
        legend_png("rgb")


def test_rgb_passthrough_rounds_and_clips_to_8_bits():
    values = np.float32([[[-5, 0.4, 0.6, 254.6, 300, np.nan]]])
    assert rgb8(values).tolist() == [[[0, 0, 1, 255, 255, 0]]]


def test_npy_saturates_beyond_float16_instead_of_overflowing() -> None:
    from tiles.encode import encode_npy

    data = np.array([[[65535.0, -1e6, 48.0]]])
    loaded = np.load(io.BytesIO(encode_npy(data, np.zeros((1, 3), bool))))
    np.testing.assert_array_equal(loaded[0, 0], np.array([65504.0, -65504.0, 48.0], np.float16))
