"""Features computed block by block with halos equal features computed on the whole image.

The scene is the Autzen ortho at 0.6 m (~1700×2300 px: 4×5 blocks of 512 px, and no-data
corners where the rotated footprint does not cover the UTM grid). The reference reads the whole
image layer at once, pads it by the halo with numpy 'reflect', computes the raw features and
the stack with the scene's saved feature set, and crops the halo.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from mollsvc.features import BlockInputs, FeatureParams, feature_stack, raw_features
from mollsvc.service.features import (
    FEATURE_NODATA,
    FEATURE_SCALE,
    compute_features,
    feature_layer_name,
    fit_feature_set,
)
from mollsvc.service.scenes import FeatureSetRegistry
from tiles.store import SceneStore


@pytest.fixture(scope="module")
def stored_and_reference(autzen_scene):
    """(stored feature values (k, rows, cols) masked, reference stack, reference validity)."""
    store, scene, _ = autzen_scene
    featureset = FeatureSetRegistry(store.data_dir).load(scene.manifest["default_feature_set"])
    grid = scene.grid
    everything = Window(0, 0, grid.width, grid.height)
    image = scene.reader("image").read(everything)
    halo = featureset.params.halo_px(grid.resolution)
    pad = ((0, 0), (halo, halo), (halo, halo))
    data = np.pad(np.ma.getdata(image), pad, mode="reflect")
    valid = ~np.pad(np.ma.getmaskarray(image), pad, mode="reflect").any(axis=0)
    rgb = data.astype(np.float32) / np.float32(255.0)
    raw = raw_features(BlockInputs(valid=valid, rgb=rgb), featureset.params, grid.resolution)
    core = (slice(None), slice(halo, halo + grid.height), slice(halo, halo + grid.width))
    reference = feature_stack(np.ascontiguousarray(raw[core]), featureset)
    stored = scene.reader(feature_layer_name(featureset.id)).read_values(everything)
    return stored, reference, valid[core[1:]], featureset


def test_scene_spans_several_blocks_in_each_direction(autzen_scene):
    grid = autzen_scene[1].grid
    assert grid.width > 3 * 512 and grid.height > 4 * 512


def test_blockwise_features_equal_whole_image_features_within_int8_quantisation(
    stored_and_reference,
):
    stored, reference, valid, featureset = stored_and_reference
    assert stored.shape == reference.shape == (len(featureset.names), *valid.shape)
    values = np.ma.getdata(stored)[:, valid]
    expected = reference[:, valid]
    error = np.abs(values - expected)
    worst = error.max(axis=1)
    bad = {n: float(e) for n, e in zip(featureset.names, worst, strict=True)}
    assert (worst <= 0.5 * FEATURE_SCALE + 2e-4).all(), bad
    # and stored values are the reference rounded to the nearest 1/127 almost everywhere
    assert np.mean(np.rint(expected / FEATURE_SCALE) * FEATURE_SCALE == values) > 0.999


def test_features_are_masked_exactly_where_the_imagery_has_no_data(stored_and_reference):
    stored, _, valid, _ = stored_and_reference
    mask = np.ma.getmaskarray(stored)
    np.testing.assert_array_equal(mask, np.broadcast_to(~valid, mask.shape))
    # the rotated footprint leaves no-data corners in the UTM grid
    assert 0.01 < (~valid).mean() < 0.3
    assert not valid[0, 0] and not valid[-1, -1]


def test_no_data_is_stored_as_the_nodata_code_and_valid_values_are_in_range(autzen_scene):
    _, scene, _ = autzen_scene
    reader = scene.reader(feature_layer_name(scene.manifest["default_feature_set"]))
    assert reader.nodata == FEATURE_NODATA
    raw = reader.read(Window(0, 0, 600, 600))
    assert (np.ma.getdata(raw)[np.ma.getmaskarray(raw)] == FEATURE_NODATA).all()
    assert raw.compressed().min() >= -127 and raw.compressed().max() <= 127


def test_memberships_sum_to_one_and_the_constant_is_one(stored_and_reference):
    stored, _, valid, featureset = stored_and_reference
    names = featureset.names
    gmm = [i for i, n in enumerate(names) if n.startswith("gmm_")]
    values = np.ma.getdata(stored)[:, valid]
    np.testing.assert_allclose(values[gmm].sum(axis=0), 1.0, atol=len(gmm) * 0.5 * FEATURE_SCALE)
    np.testing.assert_array_equal(values[names.index("const")], 1.0)
    assert values[: len(featureset.raw_names)].min() >= -1 and values.max() <= 1


def test_fitting_and_computing_in_one_go_equals_fitting_then_computing(autzen_scene, tmp_path):
    """Ingest fits and computes in one overlapped pipeline (`fit_and_compute_features`); the
    two separate steps on a copy of the scene give the same feature set and the same pixels."""
    store, scene, _ = autzen_scene
    overlapped = FeatureSetRegistry(store.data_dir).load(scene.manifest["default_feature_set"])
    shutil.copytree(scene.folder, tmp_path / "scenes" / scene.name)
    copy = SceneStore(tmp_path).open(scene.name)
    separate = fit_feature_set(copy, overlapped.params)
    assert separate.to_dict() == overlapped.to_dict()
    layer = compute_features(copy, separate)
    with rasterio.open(scene.path(layer.name)) as a, rasterio.open(copy.path(layer.name)) as b:
        assert a.profile == b.profile
        assert np.array_equal(a.read(), b.read())
        assert a.overviews(1) == b.overviews(1)


def test_a_feature_set_without_context_windows_keeps_its_id_and_one_with_them_round_trips(
    autzen_scene,
):
    """Feature sets saved before context windows existed have no "context_m" key: one
    without windows writes none (its id, a hash of the dict, is unchanged); one with them
    keeps them through JSON. Likewise height steps: a set of imagery holds none, whatever
    the parameters asked for, and writes no key."""
    import dataclasses
    import json

    from mollsvc.features import FeatureSet

    store, scene, _ = autzen_scene
    featureset = FeatureSetRegistry(store.data_dir).load(scene.manifest["default_feature_set"])
    assert "context_m" not in featureset.to_dict()["params"]
    assert "height_steps_m" not in featureset.to_dict()["params"]
    assert featureset.params.height_steps_m == () != FeatureParams().height_steps_m
    assert featureset.id == scene.manifest["default_feature_set"]
    params = dataclasses.replace(featureset.params, context_m=(1.0, 10.0))
    wider = dataclasses.replace(featureset, params=params)
    back = FeatureSet.from_dict(json.loads(json.dumps(wider.to_dict())))
    assert back.params.context_m == (1.0, 10.0) and back.id == wider.id != featureset.id
