"""Gaussian-mixture memberships against scikit-learn's GaussianMixture on real pixels."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rasterio
from sklearn.mixture import GaussianMixture

from mollsvc.features.mixture import CHUNK, MixtureModel


@pytest.fixture(scope="module")
def pixels(shared_data) -> np.ndarray:
    """(n, 3) float64: RGB of a real Dubai image scaled to [-1, 1], more than one chunk."""
    with rasterio.open(shared_data / "dubai" / "tile_3" / "images" / "image_part_002.jpg") as ds:
        rgb = ds.read().reshape(3, -1).T.astype(np.float64)
    x = rgb[::5][:80000] / 127.5 - 1.0
    assert len(x) > CHUNK
    return x


def test_fit_equals_sklearn_fit_with_the_same_hyperparameters(pixels):
    sample = pixels[::150]
    ours = MixtureModel.fit(sample, components=4, seed=7)
    ref = GaussianMixture(
        n_components=4, covariance_type="full", random_state=7, reg_covar=1e-4
    ).fit(sample)
    np.testing.assert_allclose(ours.weights, ref.weights_, rtol=1e-10)
    np.testing.assert_allclose(ours.means, ref.means_, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ours.precisions_cholesky, ref.precisions_cholesky_, rtol=1e-10)


def test_memberships_equal_sklearn_predict_proba_and_columns_sum_to_one(pixels):
    sample = pixels[::150]
    model = MixtureModel.fit(sample, components=4, seed=3)
    ref = GaussianMixture(
        n_components=4, covariance_type="full", random_state=3, reg_covar=1e-4
    ).fit(sample)
    x = np.ascontiguousarray(pixels.T)  # feature-major (d, n), n > one chunk
    got = model.memberships(x)
    assert got.shape == (4, x.shape[1]) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref.predict_proba(pixels).T, atol=2e-4)
    np.testing.assert_allclose(got.sum(axis=0), 1.0, atol=1e-5)
    assert np.all(got >= 0)


def test_to_sklearn_predicts_the_same_probabilities_as_memberships(pixels):
    model = MixtureModel.fit(pixels[::150], components=3, seed=1)
    x = pixels[:20000]
    np.testing.assert_allclose(
        model.memberships(np.ascontiguousarray(x.T)),
        model.to_sklearn().predict_proba(x).T,
        atol=2e-4,
    )


def test_dict_round_trip_through_json_keeps_memberships_exactly(pixels):
    model = MixtureModel.fit(pixels[::150], components=3, seed=2)
    again = MixtureModel.from_dict(json.loads(json.dumps(model.to_dict())))
    x = np.ascontiguousarray(pixels[:5000].T)
    np.testing.assert_array_equal(again.memberships(x), model.memberships(x))
