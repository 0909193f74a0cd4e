"""A feature set saved from one scene, applied to another, gives the same features for the same
pixels.

Scene A is a real Dubai image (assigned grid). Scene B is a crop of A's pixels saved as a new
non-georeferenced PNG and placed at the crop's position in A's assigned grid, ingested with A's
saved feature set. Away from B's edges (further than the halo) features must agree.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import rasterio
from rasterio.crs import CRS
from rasterio.windows import Window

from mollsvc.features import FeatureParams
from mollsvc.service.features import FEATURE_SCALE, feature_layer_name
from mollsvc.service.scenes import FeatureSetRegistry, ingest
from tiles.errors import InvalidInput
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import SceneStore

PIXEL = 0.5
ORIGIN = (318500.0, 2777500.0)
CROP_ROWS, CROP_COLS = slice(90, 430), slice(140, 610)


@pytest.fixture(scope="module")
def scenes(shared_data, tmp_path_factory):
    """(store, scene A, scene B, A's feature set)."""
    data_dir = tmp_path_factory.mktemp("transfer-data")
    source = shared_data / "dubai" / "tile_1" / "images" / "image_part_001.jpg"
    with rasterio.open(source) as ds:
        pixels = ds.read()
    crop_path = data_dir / "crop.png"
    crop = pixels[:, CROP_ROWS, CROP_COLS]
    assert cv2.imwrite(str(crop_path), np.ascontiguousarray(np.moveaxis(crop[::-1], 0, -1)))
    store = SceneStore(data_dir)
    crs = CRS.from_epsg(32640)
    a = ingest(
        store,
        "dubai-a",
        [InputRaster("image", source)],
        assigned=AssignedGeoref(crs, PIXEL, ORIGIN),
        params=FeatureParams(mixture_samples=4000, mixture_components=4),
    )
    featureset = FeatureSetRegistry(data_dir).load(a.manifest["default_feature_set"])
    origin_b = (ORIGIN[0] + CROP_COLS.start * PIXEL, ORIGIN[1] - CROP_ROWS.start * PIXEL)
    b = ingest(
        store,
        "dubai-b",
        [InputRaster("image", crop_path)],
        assigned=AssignedGeoref(crs, PIXEL, origin_b),
        featureset=featureset,
    )
    return store, a, b, featureset


def test_the_crop_holds_the_same_pixels_at_the_same_world_coordinates(scenes):
    _, a, b, _ = scenes
    window = a.grid.window_for_bounds(*b.grid.bounds)
    assert (int(window.col_off), int(window.row_off)) == (CROP_COLS.start, CROP_ROWS.start)
    whole_b = Window(0, 0, b.grid.width, b.grid.height)
    np.testing.assert_array_equal(a.read("image", window), b.read("image", whole_b))


def test_scene_b_uses_the_feature_set_of_scene_a_and_saves_no_new_one(scenes):
    store, a, b, featureset = scenes
    assert b.manifest["default_feature_set"] == a.manifest["default_feature_set"] == featureset.id
    assert feature_layer_name(featureset.id) in b.layers
    assert FeatureSetRegistry(store.data_dir).ids() == [featureset.id]


def test_features_of_identical_pixels_agree_away_from_the_crop_edges(scenes):
    _, a, b, featureset = scenes
    layer = feature_layer_name(featureset.id)
    halo = featureset.params.halo_px(PIXEL)
    height, width = b.grid.height - 2 * halo, b.grid.width - 2 * halo
    in_b = Window(halo, halo, width, height)
    in_a = Window(CROP_COLS.start + halo, CROP_ROWS.start + halo, width, height)
    fa = a.reader(layer).read_values(in_a)
    fb = b.reader(layer).read_values(in_b)
    assert not np.ma.getmaskarray(fa).any() and not np.ma.getmaskarray(fb).any()
    difference = np.abs(np.ma.getdata(fa) - np.ma.getdata(fb))
    # the same pixels and feature set give the same float features; storage rounds them to
    # 1/127, so a value on a rounding boundary may land one step apart
    assert difference.max() <= FEATURE_SCALE + 1e-6
    assert np.mean(difference == 0) > 0.999


def test_features_near_the_crop_edges_see_reflected_context_and_may_differ(scenes):
    _, a, b, featureset = scenes
    layer = feature_layer_name(featureset.id)
    edge_b = b.reader(layer).read_values(Window(0, 0, b.grid.width, 2))
    edge_a = a.reader(layer).read_values(Window(CROP_COLS.start, CROP_ROWS.start, b.grid.width, 2))
    gabor = featureset.names.index("gabor")
    assert np.abs(np.ma.getdata(edge_a)[gabor] - np.ma.getdata(edge_b)[gabor]).max() > 0


def test_feature_set_for_other_inputs_is_refused_and_leaves_no_scene(scenes, shared_data):
    store, _, _, featureset = scenes
    folder = shared_data / "ign_montpellier"
    with pytest.raises(InvalidInput, match="needs layers image"):
        ingest(
            store,
            "ign-with-dubai-features",
            [
                InputRaster("image", folder / "ortho_rgb_0p2m.tif"),
                InputRaster("dsm", folder / "derived_dsm_0p2m.tif"),
            ],
            featureset=featureset,
        )
    assert store.names() == ["dubai-a", "dubai-b"]
    assert sorted(p.name for p in store.root.iterdir()) == ["dubai-a", "dubai-b"]
