"""Colour imagery with a near-infrared band (4-band NAIP, whose 4th band is tagged alpha)
gains an NDVI feature. Reference: the source file read by GDAL, NDVI by its formula, rescaled
with the feature set's fitted range, against the stored feature band read back."""

from __future__ import annotations

import numpy as np
import pytest
import rasterio
from missions_helpers import dubai_image, ingest_dubai
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.windows import Window

from mollsvc.features import BlockInputs, FeatureParams, feature_stack, raw_features
from mollsvc.service.features import FEATURE_SCALE, feature_layer_name, scene_inputs
from mollsvc.service.scenes import FeatureSetRegistry, ingest
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import Scene, SceneStore

PATCH = "chesapeake/patches/wv_1m_2014-m_3708020_sw_17_1-3_naip.tif"


@pytest.fixture(scope="module")
def naip_scene(shared_data, tmp_path_factory):
    source = shared_data / PATCH
    if not source.is_file():
        pytest.skip(f"{source} not found")
    store = SceneStore(tmp_path_factory.mktemp("naip-data"))
    scene = ingest_naip(store, "naip", source, params=FeatureParams(mixture_samples=4000))
    return store, scene, source


def ingest_naip(store: SceneStore, name: str, source, **features) -> Scene:
    """The NAIP patch on an assigned 1 m UTM 17N grid, cells = source pixels (nearest);
    `features`: `params` to fit a feature set, or `featureset` to apply one."""
    grid = AssignedGeoref(CRS.from_epsg(32617), 1.0, (500000.0, 4100000.0))
    return ingest(
        store,
        name,
        [InputRaster("image", source)],
        assigned=grid,
        resampling=Resampling.nearest,
        **features,
    )


def test_four_band_imagery_has_an_ndvi_feature_by_its_formula(naip_scene):
    store, scene, source = naip_scene
    assert scene_inputs(scene) == ("image", "nir")
    featureset = FeatureSetRegistry(store.data_dir).load(scene.manifest["default_feature_set"])
    assert featureset.inputs == ("image", "nir")
    assert featureset.raw_names[:5] == ("hue_sin", "hue_cos", "saturation", "value", "ndvi")
    with rasterio.open(source) as ds:
        red, nir = ds.read(1).astype(np.float64), ds.read(4).astype(np.float64)
    ndvi = np.divide(nir - red, nir + red, out=np.zeros_like(red), where=nir + red > 0)
    j = featureset.raw_names.index("ndvi")
    low, high = featureset.low[j], featureset.high[j]
    expected = np.clip(2 * (ndvi - low) / (high - low) - 1, -1, 1)
    grid = scene.grid
    stored = scene.reader(feature_layer_name(featureset.id)).read_values(
        Window(0, 0, grid.width, grid.height)
    )
    got = np.ma.getdata(stored)[featureset.names.index("ndvi")]
    assert got.shape == expected.shape == (256, 256)
    np.testing.assert_allclose(got, expected, atol=FEATURE_SCALE / 2 + 1e-6)
    # vegetation and bare ground differ: the band carries information, not a constant
    assert np.std(got) > 0.2


def test_a_colour_feature_set_without_nir_applies_to_four_band_imagery(naip_scene, shared_data):
    """A feature set fitted on RGB imagery gives a 4-band scene features in its own space:
    the NIR band is not read, and the stack equals the one computed from the RGB bands."""
    store, _, source = naip_scene
    rgb = ingest_dubai(store.data_dir, "dubai-rgb", dubai_image(shared_data, 2, 1), (3e5, 2.7e6))
    featureset = FeatureSetRegistry(store.data_dir).load(rgb.manifest["default_feature_set"])
    assert featureset.inputs == ("image",) and "ndvi" not in featureset.names
    applied = ingest_naip(store, "naip-in-rgb-space", source, featureset=featureset)
    window = Window(0, 0, applied.grid.width, applied.grid.height)
    stored = applied.reader(feature_layer_name(featureset.id)).read_values(window)
    assert stored.shape[0] == len(featureset.names)
    image = applied.reader("image").read(window)
    rgb_only = np.ma.getdata(image)[:3].astype(np.float32) / np.float32(255.0)
    halo = featureset.params.halo_px(1.0)
    padded = np.pad(rgb_only, ((0, 0), (halo, halo), (halo, halo)), mode="reflect")
    valid = np.ones(padded.shape[1:], bool)
    raw = raw_features(BlockInputs(valid=valid, rgb=padded), featureset.params, 1.0)
    reference = feature_stack(np.ascontiguousarray(raw[:, halo:-halo, halo:-halo]), featureset)
    np.testing.assert_allclose(np.ma.getdata(stored), reference, atol=FEATURE_SCALE / 2 + 1e-5)
