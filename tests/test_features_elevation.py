"""Elevation features: slope of planes of known inclination, DSM − DTM on real IGN rasters."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio
import scipy.ndimage as ndi

from mollsvc.features import FeatureParams
from mollsvc.features.elevation import (
    fill_missing,
    height_above_ground,
    height_steps,
    roughness,
    slope_degrees,
)


@pytest.mark.parametrize(
    ("dz_dx", "dz_dy", "resolution_m"),
    [(math.tan(math.radians(30.0)), 0.0, 0.5), (0.03, -0.04, 2.0), (0.0, 0.0, 1.0)],
)
def test_slope_of_a_plane_is_arctan_of_its_gradient_everywhere(dz_dx, dz_dy, resolution_m):
    rows, cols = np.mgrid[0:40, 0:55]
    x, y = cols * resolution_m, -rows * resolution_m  # metres, y northward
    plane = (120.0 + dz_dx * x + dz_dy * y).astype(np.float32)
    expected = math.degrees(math.atan(math.hypot(dz_dx, dz_dy)))
    slope = slope_degrees(plane, resolution_m)
    assert slope.dtype == np.float32 and slope.shape == plane.shape
    np.testing.assert_allclose(slope, expected, atol=2e-3)


def test_thirty_degree_plane_has_thirty_degree_slope():
    rows = np.mgrid[0:20, 0:20][0]
    plane = math.tan(math.radians(30.0)) * rows * 0.25
    np.testing.assert_allclose(slope_degrees(plane, 0.25), 30.0, atol=1e-4)


def read_ign(shared_data, name: str) -> np.ndarray:
    with rasterio.open(shared_data / "ign_montpellier" / name) as ds:
        band = ds.read(1, masked=True)
    assert not np.ma.getmaskarray(band).any()
    return np.ma.getdata(band)


def test_height_above_ground_is_dsm_minus_dtm_and_matches_ign_ndsm(shared_data):
    dsm = read_ign(shared_data, "derived_dsm_0p2m.tif")
    dtm = read_ign(shared_data, "derived_dtm_0p2m.tif")
    ndsm = read_ign(shared_data, "derived_ndsm_0p2m.tif")  # the dataset's own max(DSM−DTM, 0)
    hag = height_above_ground(dsm, dtm)
    assert hag.dtype == np.float32
    np.testing.assert_allclose(hag, dsm.astype(np.float64) - dtm, atol=1e-5)
    above = dsm >= dtm
    np.testing.assert_allclose(hag[above], ndsm[above], atol=1e-5)
    assert hag.max() > 2.0  # real objects (trees, buildings) in the tile


def test_height_steps_are_logistics_of_width_a_quarter_of_their_height():
    hag = np.array([-3.0, 0.0, 0.25, 0.5, 0.75, 1.0, 2.0, 40.0, 1e6], np.float32)
    steps = height_steps(hag, (0.5, 2.0))
    assert [s.dtype for s in steps] == [np.float32, np.float32]
    for t, step in zip((0.5, 2.0), steps, strict=True):
        expected = [1.0 / (1.0 + math.exp(-(h - t) / (t / 4))) if h < 100 else 1.0 for h in hag]
        np.testing.assert_allclose(step, expected, atol=1e-6)
    np.testing.assert_allclose(steps[0][3], 0.5)  # half at its height
    assert height_steps(hag, ()) == []
    for bad in [(0.0,), (-1.0,), (1.0, 1.0), (float("inf"),)]:
        with pytest.raises(ValueError, match="height steps"):
            FeatureParams(height_steps_m=bad)
    assert FeatureParams(height_steps_m=(1, 2)).height_steps_m == (1.0, 2.0)


def test_roughness_is_the_window_std_of_the_surface(shared_data):
    dsm = read_ign(shared_data, "derived_dsm_0p2m.tif").astype(np.float64)
    mean = ndi.uniform_filter(dsm, 7, mode="mirror")
    # relative to the mean height so the reference does not lose digits to cancellation
    centred = dsm - dsm.mean()
    var = ndi.uniform_filter(centred**2, 7, mode="mirror") - (mean - dsm.mean()) ** 2
    np.testing.assert_allclose(roughness(dsm, 7), np.sqrt(np.maximum(var, 0)), atol=2e-3)


def test_fill_missing_replaces_nans_by_the_valid_mean_and_reports_validity():
    elevation = np.array([[1.0, np.nan], [3.0, 8.0]], np.float32)
    filled, valid = fill_missing(elevation)
    np.testing.assert_array_equal(filled, [[1.0, 4.0], [3.0, 8.0]])
    np.testing.assert_array_equal(valid, [[True, False], [True, True]])
    filled, valid = fill_missing(np.full((2, 2), np.nan, np.float32))
    np.testing.assert_array_equal(filled, 0.0)
    assert not valid.any()
