"""Ingest of real inputs of different kinds: valid COGs on the requested grid, pixels that read
back equal to the source at the same world coordinate.

- Autzen ortho (Oregon Lambert, international feet) → UTM 10N at 0.6 m;
- IGN Montpellier ortho 0.2 m + DSM/DTM 0.5 m (EPSG:2154) → the ortho's grid;
- a Dubai JPG without georeference, placed with an assigned grid.
All ingests use nearest resampling, so a scene pixel is exactly one source pixel.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import rasterio
import rasterio.warp
from rasterio.crs import CRS
from rasterio.enums import Resampling
from rasterio.windows import Window
from rio_cogeo.cogeo import cog_validate

from mollsvc.features import FeatureParams
from mollsvc.service.features import FEATURE_SCALE
from mollsvc.service.scenes import FeatureSetRegistry, ingest
from tiles.errors import InvalidInput
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import GEOREF_ASSIGNED, GEOREF_SURVEYED, SceneStore

FAST = FeatureParams(mixture_samples=4000)
DUBAI_GRID = AssignedGeoref(CRS.from_epsg(32640), 0.5, (318500.0, 2777500.0))


@pytest.fixture(scope="module")
def ign(shared_data, tmp_path_factory):
    """(scene, folder of sources): IGN ortho + DSM + DTM at the ortho's native 0.2 m grid."""
    folder = shared_data / "ign_montpellier"
    store = SceneStore(tmp_path_factory.mktemp("ign-data"))
    scene = ingest(
        store,
        "montpellier",
        [
            InputRaster("dtm", folder / "derived_dtm_0p5m.tif"),
            InputRaster("image", folder / "ortho_rgb_0p2m.tif"),
            InputRaster("dsm", folder / "derived_dsm_0p5m.tif"),
        ],
        resampling=Resampling.nearest,
        params=FAST,
    )
    return scene, folder


@pytest.fixture(scope="module")
def dubai(shared_data, tmp_path_factory):
    """(scene, source path): a non-georeferenced Dubai JPG placed with an assigned UTM grid."""
    source = shared_data / "dubai" / "tile_2" / "images" / "image_part_004.jpg"
    store = SceneStore(tmp_path_factory.mktemp("dubai-data"))
    scene = ingest(
        store,
        "dubai-t2-004",
        [InputRaster("image", source)],
        assigned=DUBAI_GRID,
        resampling=Resampling.nearest,
        params=FAST,
    )
    return scene, source


def whole(scene, layer: str) -> np.ma.MaskedArray:
    return scene.read(layer, Window(0, 0, scene.grid.width, scene.grid.height))


def feature_layer(scene) -> str:
    return f"features-{scene.manifest['default_feature_set']}"


# COG structure


@pytest.mark.parametrize(
    ("scene_fixture", "layer", "bands", "overviews"),
    [
        ("autzen_scene", "image", ("red", "green", "blue"), True),
        ("autzen_scene", "features", None, True),
        ("ign", "image", ("red", "green", "blue"), False),  # 252 px: smaller than one block
        ("ign", "dsm", ("elevation",), False),
        ("ign", "dtm", ("elevation",), False),
        ("ign", "features", None, False),
        ("dubai", "image", ("red", "green", "blue"), True),
        ("dubai", "features", None, True),
    ],
)
def test_every_layer_is_a_valid_cog_with_512_blocks_and_band_names(
    request, scene_fixture, layer, bands, overviews
):
    scene = request.getfixturevalue(scene_fixture)[1 if scene_fixture == "autzen_scene" else 0]
    name = feature_layer(scene) if layer == "features" else layer
    path = scene.path(name)
    is_valid, errors, _ = cog_validate(str(path))
    assert is_valid, errors
    with rasterio.open(path) as ds:
        assert ds.driver == "GTiff" and ds.crs == scene.grid.crs
        assert ds.transform.almost_equals(scene.grid.transform, precision=1e-9)
        assert (ds.height, ds.width) == scene.grid.shape
        assert set(ds.block_shapes) == {(512, 512)}
        expected = bands or tuple(scene.layer(name).bands)
        assert ds.descriptions == expected
        assert tuple(scene.layer(name).bands) == expected
        if overviews:
            assert ds.overviews(1), "a scene larger than one block needs overviews"
            assert all(ds.overviews(b) == ds.overviews(1) for b in ds.indexes)


# (a) Autzen: feet → UTM


def test_autzen_in_feet_goes_to_utm_at_the_requested_resolution(autzen_scene):
    _, scene, source = autzen_scene
    grid = scene.grid
    assert grid.crs.to_epsg() == 32610  # Eugene, Oregon: UTM zone 10N
    assert grid.resolution == pytest.approx(0.6)
    assert scene.georeference == GEOREF_SURVEYED
    with rasterio.open(source) as ds:
        # the whole source footprint, densely sampled along its edges, lies inside the grid
        n = 200
        cols = np.r_[np.linspace(0, ds.width, n), np.full(n, ds.width), np.linspace(0, ds.width, n)]
        rows = np.r_[np.zeros(n), np.linspace(0, ds.height, n), np.full(n, ds.height)]
        cols, rows = np.r_[cols, np.zeros(n)], np.r_[rows, np.linspace(0, ds.height, n)]
        x, y = ds.transform @ (cols, rows)
        ux, uy = rasterio.warp.transform(ds.crs, grid.crs, x, y)
    left, bottom, right, top = grid.bounds
    assert left <= min(ux) < left + 0.6 and right - 0.6 < max(ux) <= right
    assert bottom <= min(uy) < bottom + 0.6 and top - 0.6 < max(uy) <= top
    # 3248 × 4385 ft ≈ 990 × 1337 m, rotated slightly by the change of projection
    assert 990 / 0.6 < grid.width < 1.1 * 1337 / 0.6 and 1337 / 0.6 < grid.height < 1.1 * 1337 / 0.6


def test_autzen_pixels_equal_the_source_pixel_at_the_same_world_coordinate(autzen_scene):
    _, scene, source = autzen_scene
    grid = scene.grid
    stored = whole(scene, "image")
    rng = np.random.default_rng(0)
    rows = rng.integers(0, grid.height, 20000)
    cols = rng.integers(0, grid.width, 20000)
    x, y = grid.rowcol_to_xy(rows, cols)
    with rasterio.open(source) as ds:
        sx, sy = rasterio.warp.transform(grid.crs, ds.crs, x, y)
        scol, srow = ~ds.transform @ (np.asarray(sx), np.asarray(sy))
        src = ds.read()
        inside = (scol >= 0) & (scol < ds.width) & (srow >= 0) & (srow < ds.height)
        far_out = (scol < -2) | (scol > ds.width + 2) | (srow < -2) | (srow > ds.height + 2)
    # away from source pixel edges, nearest resampling has one answer
    frac_c, frac_r = scol % 1, srow % 1
    clear = inside & (np.abs(frac_c - 0.5) < 0.3) & (np.abs(frac_r - 0.5) < 0.3)
    assert clear.sum() > 5000
    r, c = rows[clear], cols[clear]
    sr, sc = srow[clear].astype(int), scol[clear].astype(int)
    expected = src[:, sr, sc]
    got = stored[:, r, c]
    np.testing.assert_array_equal(np.ma.getmaskarray(got), expected == 0)  # nodata 0, per band
    keep = ~np.ma.getmaskarray(got)
    np.testing.assert_array_equal(np.ma.getdata(got)[keep], expected[keep])
    # outside the source footprint (the rotated grid's corners) the scene has no data
    assert far_out.sum() > 100
    assert np.ma.getmaskarray(stored[:, rows[far_out], cols[far_out]]).all()


# (b) IGN: ortho + DTM + DSM in EPSG:2154


def test_ign_scene_has_exactly_the_orthos_native_grid(ign):
    scene, folder = ign
    with rasterio.open(folder / "ortho_rgb_0p2m.tif") as ds:
        assert scene.grid.crs == ds.crs
        assert scene.grid.shape == (ds.height, ds.width)
        assert scene.grid.transform.almost_equals(ds.transform, precision=1e-6)


def test_ign_scene_has_image_dsm_dtm_and_a_hag_feature(ign):
    scene, _ = ign
    assert {"image", "dsm", "dtm", feature_layer(scene)} == set(scene.layers)
    assert scene.georeference == GEOREF_SURVEYED
    featureset = FeatureSetRegistry(scene.folder.parents[1]).load(
        scene.manifest["default_feature_set"]
    )
    assert featureset.inputs == ("image", "dsm", "dtm")
    assert {"slope", "roughness", "hag"} <= set(featureset.raw_names)
    assert "hag" in scene.layer(feature_layer(scene)).bands


def test_ign_ortho_pixels_equal_the_source_at_the_same_world_coordinate(ign):
    scene, folder = ign
    stored = whole(scene, "image")
    rows, cols = np.mgrid[0 : scene.grid.height, 0 : scene.grid.width]
    x, y = scene.grid.rowcol_to_xy(rows.ravel(), cols.ravel())
    with rasterio.open(folder / "ortho_rgb_0p2m.tif") as ds:
        src = ds.read(masked=True)
        sr, sc = rasterio.transform.rowcol(ds.transform, x, y)
        sr, sc = np.asarray(sr), np.asarray(sc)
    inside = (sr >= 0) & (sr < src.shape[1]) & (sc >= 0) & (sc < src.shape[2])
    assert inside.sum() == src.shape[1] * src.shape[2]  # every source pixel is in the scene
    got = stored[:, rows.ravel()[inside], cols.ravel()[inside]]
    expected = src[:, sr[inside], sc[inside]]
    np.testing.assert_array_equal(np.ma.getmaskarray(got), np.ma.getmaskarray(expected))
    np.testing.assert_array_equal(got.compressed(), expected.compressed())
    assert np.ma.getmaskarray(expected).any()  # the ortho's nodata (255) is kept as no data
    assert np.ma.getmaskarray(stored[:, rows.ravel()[~inside], cols.ravel()[~inside]]).all()


@pytest.mark.parametrize("layer", ["dsm", "dtm"])
def test_ign_elevation_equals_the_half_metre_source_at_the_same_world_coordinate(ign, layer):
    scene, folder = ign
    stored = whole(scene, layer)[0]
    assert stored.dtype == np.float32
    rows, cols = np.mgrid[0 : scene.grid.height, 0 : scene.grid.width]
    x, y = scene.grid.rowcol_to_xy(rows.ravel(), cols.ravel())
    with rasterio.open(folder / f"derived_{layer}_0p5m.tif") as ds:
        src = ds.read(1)
        scol, srow = ~ds.transform @ (x, y)
    inside = (scol >= 0) & (scol < src.shape[1]) & (srow >= 0) & (srow < src.shape[0])
    clear = inside & (np.abs(scol % 1 - 0.5) < 0.45) & (np.abs(srow % 1 - 0.5) < 0.45)
    assert clear.sum() >= 0.6 * src.size
    got = np.ma.getdata(stored)[rows.ravel()[clear], cols.ravel()[clear]]
    np.testing.assert_array_equal(got, src[srow[clear].astype(int), scol[clear].astype(int)])
    # the 0.5 m rasters start 0.2 m inside the ortho: the scene's outer ring has no elevation
    h, w = src.shape
    outside = (scol < -0.05) | (scol > w + 0.05) | (srow < -0.05) | (srow > h + 0.05)
    assert outside.sum() > 0
    assert np.isnan(np.ma.getdata(stored)[rows.ravel()[outside], cols.ravel()[outside]]).all()


def test_ign_hag_feature_is_the_rescaled_dsm_minus_dtm(ign):
    scene, _ = ign
    featureset = FeatureSetRegistry(scene.folder.parents[1]).load(
        scene.manifest["default_feature_set"]
    )
    k = featureset.raw_names.index("hag")
    features = scene.reader(feature_layer(scene)).read_values(
        Window(0, 0, scene.grid.width, scene.grid.height)
    )
    dsm, dtm = whole(scene, "dsm")[0], whole(scene, "dtm")[0]
    hag = np.ma.getdata(dsm).astype(np.float64) - np.ma.getdata(dtm)
    lo, hi = featureset.low[k], featureset.high[k]
    expected = np.clip(2 * (hag - lo) / (hi - lo) - 1, -1, 1)
    valid = ~np.ma.getmaskarray(features[k])
    assert valid.mean() > 0.9
    assert np.isfinite(hag[valid]).all()  # no feature where elevation is missing
    np.testing.assert_allclose(
        np.ma.getdata(features[k])[valid], expected[valid], atol=0.5 * FEATURE_SCALE + 1e-5
    )
    assert not valid[np.isnan(hag)].any()


# (c) Dubai: no georeference, assigned grid


def test_dubai_scene_records_its_grid_as_assigned_not_surveyed(dubai):
    scene, _ = dubai
    assert scene.georeference == GEOREF_ASSIGNED == "assigned, not surveyed"
    georef = scene.manifest["georeference"]
    assert CRS.from_user_input(georef["assigned_crs"]).to_epsg() == 32640
    assert georef["assigned_pixel_size_m"] == 0.5
    assert georef["assigned_origin"] == [318500.0, 2777500.0]


def test_dubai_scene_grid_is_the_assigned_grid_over_the_source_pixels(dubai):
    scene, source = dubai
    with rasterio.open(source) as ds:
        shape = (ds.height, ds.width)
    assert scene.grid.crs.to_epsg() == 32640
    assert scene.grid.transform == DUBAI_GRID.transform
    assert scene.grid.shape == shape
    assert scene.grid.bounds[0] == 318500.0 and scene.grid.bounds[3] == 2777500.0


def test_dubai_scene_pixel_rc_equals_source_pixel_rc(dubai):
    scene, source = dubai
    with rasterio.open(source) as ds:
        src = ds.read()
    stored = whole(scene, "image")
    assert not np.ma.getmaskarray(stored).any()
    np.testing.assert_array_equal(np.ma.getdata(stored), src)


def test_non_georeferenced_input_without_an_assigned_grid_is_refused(shared_data, tmp_path):
    source = shared_data / "dubai" / "tile_2" / "images" / "image_part_004.jpg"
    store = SceneStore(tmp_path)
    with pytest.raises(InvalidInput, match="no georeference"):
        ingest(store, "x", [InputRaster("image", source)], features=False)
    assert store.names() == []


def test_ingest_without_features_stores_only_the_inputs(shared_data, tmp_path):
    folder: Path = shared_data / "ign_montpellier"
    store = SceneStore(tmp_path)
    scene = ingest(
        store, "irc", [InputRaster("image", folder / "ortho_irc_0p2m.tif")], features=False
    )
    assert set(scene.layers) == {"image"}
    assert "default_feature_set" not in scene.manifest
    assert store.names() == ["irc"]
    assert not (tmp_path / "featuresets").exists()


# (d) IGN LiDAR HD gridded at 2.5 m: elevation only, no imagery


def test_a_scene_of_elevation_only_has_the_dsms_grid_and_texture_of_its_height(
    shared_data, tmp_path
):
    """DSM + DTM without imagery: the scene takes the DSM's own grid, and its texture
    features are those of the height above ground DSM − DTM (here the 5 m mean, a 3 px box,
    against scipy's uniform filter away from the edges)."""
    import scipy.ndimage

    folder = shared_data / "ign_lidarhd"
    dsm_path = folder / "derived_0292_6833_dsm_2p5m.tif"
    store = SceneStore(tmp_path)
    scene = ingest(
        store,
        "lidar",
        [
            InputRaster("dsm", dsm_path),
            InputRaster("dtm", folder / "derived_0292_6833_dtm_2p5m.tif"),
        ],
        resampling=Resampling.nearest,
        params=FAST,
    )
    with rasterio.open(dsm_path) as ds:
        assert scene.grid.transform == ds.transform and scene.grid.shape == ds.shape
        assert scene.grid.crs == ds.crs
    assert set(scene.layers) == {"dsm", "dtm", feature_layer(scene)}
    featureset = FeatureSetRegistry(tmp_path).load(scene.manifest["default_feature_set"])
    steps = tuple(f"hag_over_{t:g}m" for t in (0.25, 0.5, 1, 2, 4, 8))
    assert featureset.raw_names[:6] == ("gabor", "mean_5m", "std_5m", "slope", "roughness", "hag")
    assert featureset.raw_names[6:] == steps
    hag = np.ma.getdata(whole(scene, "dsm")[0]).astype(np.float64) - np.ma.getdata(
        whole(scene, "dtm")[0]
    )
    k = featureset.raw_names.index("mean_5m")
    lo, hi = featureset.low[k], featureset.high[k]
    mean = scipy.ndimage.uniform_filter(hag, size=3, mode="mirror")
    expected = np.clip(2 * (mean - lo) / (hi - lo) - 1, -1, 1)
    feature = scene.reader(feature_layer(scene)).read_values(
        Window(0, 0, scene.grid.width, scene.grid.height)
    )[k]
    np.testing.assert_allclose(
        np.ma.getdata(feature)[1:-1, 1:-1], expected[1:-1, 1:-1], atol=0.5 * FEATURE_SCALE + 1e-5
    )
    assert hag.max() > 10  # a town: houses and trees stand out of the ground
    # the step at 1 m, stored: the logistic of (hag − 1) / 0.25 rescaled with its range
    k = featureset.raw_names.index("hag_over_1m")
    lo, hi = featureset.low[k], featureset.high[k]
    step = 1.0 / (1.0 + np.exp(-np.clip((hag - 1.0) / 0.25, -60, 60)))
    stored = np.ma.getdata(
        scene.reader(feature_layer(scene)).read_values(
            Window(0, 0, scene.grid.width, scene.grid.height)
        )[k]
    )
    expected = np.clip(2 * (step - lo) / (hi - lo) - 1, -1, 1)
    np.testing.assert_allclose(stored, expected, atol=0.5 * FEATURE_SCALE + 1e-5)
    assert (hag > 1.5).mean() > 0.2 and (hag < 0.5).mean() > 0.2  # both sides of the step


def test_a_lidar_scene_without_height_steps_stores_and_reloads_the_features_it_had_before(
    tmp_path, shared_data
):
    """`height_steps_m=()` gives the elevation features as they were before the steps: its
    feature set writes no key, so a set saved then reads back as one without steps, whose
    raw features are recomputed by the same names."""
    import dataclasses
    import json

    from mollsvc.features import FeatureSet
    from mollsvc.features.stack import raw_feature_names

    folder = shared_data / "ign_lidarhd"
    scene = ingest(
        SceneStore(tmp_path),
        "lidar",
        [
            InputRaster("dsm", folder / "derived_0292_6833_dsm_2p5m.tif"),
            InputRaster("dtm", folder / "derived_0292_6833_dtm_2p5m.tif"),
        ],
        params=dataclasses.replace(FAST, height_steps_m=()),
    )
    featureset = FeatureSetRegistry(tmp_path).load(scene.manifest["default_feature_set"])
    saved = featureset.to_dict()
    assert "height_steps_m" not in saved["params"]
    assert featureset.raw_names == ("gabor", "mean_5m", "std_5m", "slope", "roughness", "hag")
    back = FeatureSet.from_dict(json.loads(json.dumps(saved)))
    assert back.params.height_steps_m == () and back.id == featureset.id
    assert raw_feature_names(back.inputs, back.params) == back.raw_names


def test_a_scene_with_neither_imagery_nor_elevation_is_refused(tmp_path):
    with pytest.raises(InvalidInput, match=r"give imagery .* or elevation"):
        ingest(SceneStore(tmp_path), "x", [], features=False)
