"""Scoped Bayesian linear regression, its evidence and ARD, against independent references.

References: scikit-learn's BayesianRidge and ARDRegression, dense inverses and the n×n
multivariate normal, and the chain rule of probability. Hyperparameters are deliberately
not the defaults.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import scipy.stats
from missions_helpers import reference_median
from sklearn.linear_model import ARDRegression, BayesianRidge

from mollsvc.learning import (
    BayesianLinearModel,
    EvidenceProfile,
    FeatureMap,
    GroupNoise,
    SufficientStats,
    ard,
    correlated_example_weight,
    fuse,
    log_evidence,
)


def make_data(
    n: int, k: int, seed: int, noise: float = 0.35
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Overhead-like features in [-1, 1] (constant first, some correlated) and ln-cost labels."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, (n, k))
    X[:, 0] = 1.0
    if k > 3:
        X[:, 3] = np.clip(0.7 * X[:, 2] + 0.3 * X[:, 3], -1.0, 1.0)
    beta = rng.normal(0.0, 0.8, k)
    beta[0] = 4.0  # ln cost around ln(55)
    y = X @ beta + noise * rng.standard_normal(n)
    return X, y, beta


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - b) / np.linalg.norm(b))


def dense_posterior(X, y, w, alpha, s2):
    lam = np.diag(np.broadcast_to(alpha, X.shape[1])) + (X.T * w) @ X / s2
    V = np.linalg.inv(lam)
    return V @ (X.T @ (w * y)) / s2, V


# --- posterior -------------------------------------------------------------------------


@pytest.mark.parametrize("weighted", [False, True])
def test_posterior_equals_sklearn_bayesian_ridge_given_its_fitted_precisions(weighted):
    X, y, _ = make_data(300, 7, seed=3)
    w = np.random.default_rng(4).uniform(0.2, 3.0, 300) if weighted else None
    ref = BayesianRidge(fit_intercept=False, lambda_1=1e-3, alpha_2=1e-2).fit(X, y, w)
    sigma_g = 0.15
    sigma_l = np.sqrt(1.0 / ref.alpha_ - sigma_g**2)
    model = BayesianLinearModel(7, alpha=ref.lambda_, sigma_l=sigma_l, sigma_g=sigma_g)
    model.learn(X, y, w)
    np.testing.assert_allclose(model.posterior().mean, ref.coef_, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(model.covariance(), ref.sigma_, rtol=1e-9, atol=1e-15)


def test_posterior_equals_dense_inverse_with_per_feature_prior_and_weights():
    X, y, _ = make_data(250, 6, seed=5)
    w = np.random.default_rng(6).uniform(0.0, 2.0, 250)
    alpha = np.array([0.01, 2.0, 0.5, 7.0, 0.3, 40.0])
    model = BayesianLinearModel(6, alpha=alpha, sigma_l=0.3, sigma_g=0.2).learn(X, y, w)
    mean, V = dense_posterior(X, y, w, alpha, 0.3**2 + 0.2**2)
    post = model.posterior()
    np.testing.assert_allclose(post.mean, mean, rtol=1e-10)
    np.testing.assert_allclose(model.covariance(), V, rtol=1e-10, atol=1e-16)
    np.testing.assert_allclose(post.chol @ post.chol.T, np.linalg.inv(V), rtol=1e-10)


def test_learning_in_float32_equals_learning_the_same_values_in_float64():
    X, y, _ = make_data(500, 5, seed=8)
    X32 = X.astype(np.float32)
    a = SufficientStats.zeros(5).learn(X32, y)
    b = SufficientStats.zeros(5).learn(X32.astype(np.float64), y)
    np.testing.assert_array_equal(a.G, b.G)
    np.testing.assert_array_equal(a.b, b.b)


def test_posterior_cache_follows_learning_hyperparameters_and_direct_stat_changes():
    X, y, _ = make_data(100, 4, seed=9)
    model = BayesianLinearModel(4, alpha=0.5, sigma_l=0.4, sigma_g=0.1).learn(X[:50], y[:50])
    first = model.posterior().mean
    assert model.posterior() is model.posterior()
    model.learn(X[50:], y[50:])
    second = model.posterior().mean
    assert not np.allclose(first, second)
    model.sigma_l = 2.0
    third = model.posterior().mean
    assert not np.allclose(second, third)
    model.alpha = np.array([0.5, 50.0, 0.5, 0.5])
    fourth = model.posterior().mean
    assert not np.allclose(third, fourth)
    model.stats.unlearn(X[50:], y[50:])
    np.testing.assert_allclose(
        model.posterior().mean,
        dense_posterior(X[:50], y[:50], np.ones(50), model.alpha, model.noise_var)[0],
        rtol=1e-10,
    )


# --- reversible learning --------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_unlearning_a_random_subset_equals_never_learning_it(fraction):
    n, k = 4000, 12
    X, y, _ = make_data(n, k, seed=11)
    rng = np.random.default_rng(12)
    w = rng.uniform(0.5, 2.0, n)
    gone = rng.permutation(n)[: int(fraction * n)]
    kept = np.setdiff1d(np.arange(n), gone)

    model = BayesianLinearModel(k, alpha=0.2, sigma_l=0.3, sigma_g=0.25).learn(X, y, w)
    for part in np.array_split(gone, 7):  # unlearned in a different batching than learned
        model.unlearn(X[part], y[part], w[part])
    fresh = BayesianLinearModel(k, alpha=0.2, sigma_l=0.3, sigma_g=0.25)
    fresh.learn(X[kept], y[kept], w[kept])

    for name in ("G", "b", "yy", "n", "sy"):
        assert rel(getattr(model.stats, name), getattr(fresh.stats, name)) <= 1e-9
    assert rel(model.posterior().mean, fresh.posterior().mean) <= 1e-9
    assert rel(model.covariance(), fresh.covariance()) <= 1e-9


def test_unlearning_everything_one_by_one_in_another_order_restores_the_prior():
    n, k = 300, 6
    X, y, _ = make_data(n, k, seed=13)
    X *= 1000.0  # large terms: plain float64 accumulation would leave ~1e-10 residue here
    alpha = np.linspace(0.5, 3.0, k)
    model = BayesianLinearModel(k, alpha=alpha, sigma_l=0.2, sigma_g=0.1)
    for i in range(n):
        model.learn(X[i], y[i])
    peak = np.abs(model.stats.G).max()
    for i in np.random.default_rng(14).permutation(n):
        model.unlearn(X[i], y[i])
    assert np.abs(model.stats.G).max() <= 1e-28 * peak
    assert model.stats.n == 0.0
    np.testing.assert_allclose(model.posterior().mean, 0.0, atol=1e-20)
    np.testing.assert_allclose(model.covariance(), np.diag(1.0 / alpha), rtol=1e-14)


def test_adding_statistics_equals_learning_both_data_sets():
    X, y, _ = make_data(600, 5, seed=15)
    a = SufficientStats.zeros(5).learn(X[:200], y[:200])
    b = SufficientStats.zeros(5).learn(X[200:], y[200:], np.full(400, 0.5))
    both = (
        SufficientStats.zeros(5).learn(X[:200], y[:200]).learn(X[200:], y[200:], np.full(400, 0.5))
    )
    total = a + b
    np.testing.assert_allclose(total.G, both.G, rtol=1e-14)
    np.testing.assert_allclose(total.b, both.b, rtol=1e-14)
    assert total.n == pytest.approx(400.0, rel=1e-15)
    assert a.n == 200.0  # operands are not modified


def test_unlearning_examples_never_learned_is_reported():
    X, y, _ = make_data(20, 3, seed=16)
    model = BayesianLinearModel(3, alpha=1e-6, sigma_l=0.1, sigma_g=0.1).learn(X[:2], y[:2])
    model.unlearn(X[2:12], y[2:12])
    with pytest.raises(ValueError, match="not positive definite"):
        model.posterior()


@pytest.mark.parametrize(
    ("X", "y", "w"),
    [
        (np.full((3, 4), np.nan), np.zeros(3), None),
        (np.zeros((3, 4)), np.zeros(2), None),
        (np.zeros((3, 5)), np.zeros(3), None),
        (np.zeros((3, 4)), np.zeros(3), np.array([1.0, -1.0, 1.0])),
    ],
)
def test_learn_rejects_malformed_examples(X, y, w):
    stats = SufficientStats.zeros(4)
    with pytest.raises(ValueError):
        stats.learn(X, y, w)
    assert stats.n == 0.0


# --- evidence --------------------------------------------------------------------------


def test_closed_form_evidence_equals_the_n_by_n_multivariate_normal():
    n, k = 80, 5
    X, y, _ = make_data(n, k, seed=21)
    alpha = np.array([0.05, 1.5, 4.0, 0.7, 12.0])
    model = BayesianLinearModel(k, alpha=alpha, sigma_l=0.45, sigma_g=0.2).learn(X, y)
    cov = model.noise_var * np.eye(n) + X @ np.diag(1.0 / alpha) @ X.T
    expected = scipy.stats.multivariate_normal(np.zeros(n), cov).logpdf(y)
    assert model.log_evidence() == pytest.approx(expected, rel=1e-11)


def test_evidence_equals_the_chain_rule_sum_of_predictive_densities_in_any_order():
    n, k = 120, 4
    X, y, _ = make_data(n, k, seed=22)
    hyper = {"alpha": np.array([0.1, 3.0, 0.6, 2.0]), "sigma_l": 0.3, "sigma_g": 0.4}
    closed = BayesianLinearModel(k, **hyper).learn(X, y).log_evidence()
    for order in (np.arange(n), np.random.default_rng(23).permutation(n)):
        model = BayesianLinearModel(k, **hyper)
        total = 0.0
        for i in order:
            mu, sigma_p = model.predict(X[i : i + 1])
            label_sd = np.sqrt(sigma_p[0] ** 2 + hyper["sigma_g"] ** 2)
            total += scipy.stats.norm(mu[0], label_sd).logpdf(y[i])
            model.learn(X[i], y[i])
        assert total == pytest.approx(closed, rel=1e-10)


def test_integer_weights_count_as_copies_in_the_evidence():
    X, y, _ = make_data(30, 3, seed=24)
    copies = np.random.default_rng(25).integers(1, 4, 30)
    hyper = {"alpha": 0.8, "sigma_l": 0.25, "sigma_g": 0.3}
    weighted = BayesianLinearModel(3, **hyper).learn(X, y, copies.astype(float))
    Xd, yd = np.repeat(X, copies, axis=0), np.repeat(y, copies)
    cov = weighted.noise_var * np.eye(yd.size) + Xd @ Xd.T / 0.8
    expected = scipy.stats.multivariate_normal(np.zeros(yd.size), cov).logpdf(yd)
    assert weighted.log_evidence() == pytest.approx(expected, rel=1e-11)


def test_batched_log_evidence_equals_one_at_a_time_and_the_noise_profile():
    X, y, _ = make_data(400, 5, seed=26)
    alpha = np.array([0.1, 1.0, 2.0, 3.0, 4.0])
    parts = [SufficientStats.zeros(5).learn(X[i::3], y[i::3]) for i in range(3)]
    G = np.stack([p.G for p in parts])
    b = np.stack([p.b for p in parts])
    yy = np.array([p.yy for p in parts])
    n = np.array([p.n for p in parts])
    batched = log_evidence(G, b, yy, n, alpha, 0.2)
    for i, p in enumerate(parts):
        model = BayesianLinearModel(5, alpha=alpha, sigma_l=np.sqrt(0.2), sigma_g=0.0, stats=p)
        assert batched[i] == pytest.approx(model.log_evidence(), rel=1e-12)
        assert EvidenceProfile(p.G, p.b, p.yy, p.n, alpha)(0.2) == pytest.approx(
            batched[i], rel=1e-10
        )


def test_ml2_recovers_a_known_model_noise():
    n, k = 20000, 6
    rng = np.random.default_rng(31)
    X = np.column_stack([np.ones(n), rng.uniform(-1, 1, (n, k - 1))])
    sigma_l, sigma_g = 0.4, 0.2
    y = X @ rng.normal(0, 1, k) + rng.normal(0, sigma_l, n) + rng.normal(0, sigma_g, n)
    model = BayesianLinearModel(k, alpha=0.3, sigma_l=2.0, sigma_g=sigma_g).learn(X, y)
    found = model.ml2_sigma_l()
    # sd of the estimate is about s²·sqrt(2/n)/(2σ_l) ≈ 0.0025
    assert found == pytest.approx(sigma_l, abs=0.015)
    assert model.sigma_l == found
    best = model.log_evidence()
    for factor in (0.999, 1.001):  # a maximum, not just the best grid point
        model.sigma_l = found * factor
        assert model.log_evidence() < best


def test_ml2_over_candidates_picks_the_best_evidence_with_a_per_feature_prior():
    X, y, _ = make_data(300, 5, seed=32, noise=0.6)
    alpha = np.array([0.01, 0.5, 5.0, 2.0, 30.0])
    model = BayesianLinearModel(5, alpha=alpha, sigma_l=0.1, sigma_g=0.3).learn(X, y)
    candidates = np.array([0.05, 0.2, 0.4, 0.5, 0.6, 0.8, 1.5])
    by_cholesky = []
    for c in candidates:
        model.sigma_l = c
        by_cholesky.append(model.log_evidence())
    assert model.ml2_sigma_l(candidates) == candidates[int(np.argmax(by_cholesky))]
    profile = EvidenceProfile(model.stats.G, model.stats.b, model.stats.yy, model.stats.n, alpha)
    np.testing.assert_allclose(profile(candidates**2 + 0.09), by_cholesky, rtol=1e-10)


# --- ARD -------------------------------------------------------------------------------


@pytest.mark.parametrize(("n", "k", "seed"), [(800, 15, 41), (3000, 33, 42)])
def test_ard_on_sufficient_statistics_equals_sklearn_ard_regression(n, k, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, k))
    X[:, 0] = 1.0
    X[:, 1:4] += 0.5 * X[:, 4:5]  # correlated features
    beta = np.zeros(k)
    relevant = rng.choice(np.arange(1, k), k // 3, replace=False)
    beta[0] = 3.5
    beta[relevant] = rng.choice([-1, 1], relevant.size) * rng.uniform(0.2, 1.2, relevant.size)
    y = X @ beta + 0.4 * rng.standard_normal(n)

    ref = ARDRegression(fit_intercept=False).fit(X, y)
    ours = ard(SufficientStats.zeros(k).learn(X, y))

    np.testing.assert_array_equal(ours.keep, ref.coef_ != 0)
    np.testing.assert_allclose(ours.coef, ref.coef_, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(ours.alpha, ref.lambda_, rtol=1e-6)
    np.testing.assert_allclose(ours.covariance, ref.sigma_, rtol=1e-7, atol=1e-14)
    assert ours.noise_var == pytest.approx(1.0 / ref.alpha_, rel=1e-9)
    assert ours.n_iter == ref.n_iter_
    assert set(relevant) <= set(ours.indices)


def test_ard_with_fixed_noise_keeps_it_and_its_coefficients_are_the_model_posterior():
    X, _, beta = make_data(20000, 10, seed=43)
    y = X[:, :6] @ beta[:6] + np.random.default_rng(44).normal(0, 0.45, 20000)
    stats = SufficientStats.zeros(10).learn(X, y)
    result = ard(stats, noise_var=0.2, update_noise=False, tol=1e-9)
    assert result.noise_var == 0.2
    assert not result.keep.all()
    kept = result.indices
    model = BayesianLinearModel(
        kept.size, alpha=result.alpha[kept], sigma_l=np.sqrt(0.2), sigma_g=0
    )
    model.learn(X[:, kept], y)
    np.testing.assert_allclose(result.coef[kept], model.posterior().mean, rtol=1e-12)
    np.testing.assert_allclose(result.covariance, model.covariance(), rtol=1e-12)


# --- prediction and fusion -------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_predicted_sigma_equals_the_dense_formula(dtype):
    X, y, _ = make_data(500, 8, seed=51)
    model = BayesianLinearModel(8, alpha=np.geomspace(0.1, 10, 8), sigma_l=0.35, sigma_g=0.2)
    model.learn(X[:40], y[:40])  # few examples: the x'Vx term matters
    Q = np.random.default_rng(52).uniform(-1.5, 1.5, (1003, 8))
    Q[:, 0] = 1.0
    V = np.linalg.inv(np.diag(model.prior_precision()) + X[:40].T @ X[:40] / model.noise_var)
    beta = V @ X[:40].T @ y[:40] / model.noise_var
    mu, sd = model.predict(Q.astype(dtype), chunk_rows=97)
    assert mu.dtype == dtype and sd.dtype == dtype
    tol = 1e-12 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(mu, Q @ beta, rtol=tol, atol=tol * 10)
    np.testing.assert_allclose(sd, np.sqrt(0.35**2 + np.einsum("ij,jk,ik->i", Q, V, Q)), rtol=tol)


def test_predict_keeps_raster_shape_and_mean_only_matches():
    X, y, _ = make_data(200, 4, seed=53)
    model = BayesianLinearModel(4, alpha=0.4, sigma_l=0.3, sigma_g=0.3).learn(X, y)
    raster = np.random.default_rng(54).uniform(-1, 1, (13, 17, 4)).astype(np.float32)
    mu, sd = model.predict(raster, chunk_rows=50)
    assert mu.shape == sd.shape == (13, 17)
    flat_mu, flat_sd = model.predict(raster.reshape(-1, 4))
    np.testing.assert_allclose(mu.ravel(), flat_mu, rtol=1e-6)
    np.testing.assert_allclose(sd.ravel(), flat_sd, rtol=1e-6)
    np.testing.assert_allclose(model.predict(raster, return_std=False), mu, rtol=1e-5, atol=1e-6)


def test_prediction_on_stored_int8_features_equals_the_dense_formula_on_decoded_ones():
    """Band-major int8 features with a per-band scale and offset (a feature COG's form, over
    more cells than one block of the computation) predict what the dense formula gives on
    the decoded values."""
    X, y, _ = make_data(300, 6, seed=56)
    model = BayesianLinearModel(6, alpha=np.geomspace(0.2, 5, 6), sigma_l=0.4, sigma_g=0.25)
    model.learn(X[:30], y[:30])
    rng = np.random.default_rng(57)
    stored = rng.integers(-127, 128, (6, 91, 101)).astype(np.int8)
    scale, offset = rng.uniform(0.005, 0.02, 6), rng.uniform(-0.5, 0.5, 6)
    Q = (stored.reshape(6, -1).T * scale + offset).astype(np.float64)
    V = np.linalg.inv(np.diag(model.prior_precision()) + X[:30].T @ X[:30] / model.noise_var)
    beta = V @ X[:30].T @ y[:30] / model.noise_var
    mu, sd = model.predict_stored(stored, scale, offset)
    assert mu.shape == sd.shape == (91, 101) and mu.dtype == np.float32
    np.testing.assert_allclose(mu.ravel(), Q @ beta, rtol=2e-6, atol=2e-5)
    dense_sd = np.sqrt(0.4**2 + np.einsum("ij,jk,ik->i", Q, V, Q))
    np.testing.assert_allclose(sd.ravel(), dense_sd, rtol=2e-6)
    mean_only = model.predict_stored(stored, scale, offset, return_std=False)
    np.testing.assert_allclose(mean_only, mu, rtol=1e-6, atol=1e-6)


def test_fuse_is_the_normalised_product_of_the_two_gaussians():
    rng = np.random.default_rng(55)
    mu, var_p = rng.normal(4, 1, 6), rng.uniform(0.05, 2, 6)
    y_d, var_d = rng.normal(4, 1, 6), rng.uniform(0.05, 2, 6)
    mu_f, var_f = fuse(mu, var_p, y_d, var_d)
    # log N(x|mu,var_p) + log N(x|y_d,var_d) - log N(x|mu_f,var_f) must not depend on x.
    grid = np.linspace(0, 8, 9)[:, None]
    gap = (
        scipy.stats.norm.logpdf(grid, mu, np.sqrt(var_p))
        + scipy.stats.norm.logpdf(grid, y_d, np.sqrt(var_d))
        - scipy.stats.norm.logpdf(grid, mu_f, np.sqrt(var_f))
    )
    np.testing.assert_allclose(gap - gap[0], 0.0, atol=1e-11)
    assert np.all(var_f < np.minimum(var_p, var_d))


def test_fuse_without_a_direct_estimate_passes_the_prediction_through():
    mu_f, var_f = fuse([4.0, 5.0], [0.3, 0.2], [np.nan, 3.0], [np.inf, 0.2])
    np.testing.assert_allclose(mu_f, [4.0, 4.0])
    np.testing.assert_allclose(var_f, [0.3, 0.1])


# --- serialisation ---------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [0.7, np.array([0.1, 0.2, 5.0, 1.0])])
def test_model_serialisation_round_trips_exactly_through_npz(alpha):
    X, y, _ = make_data(300, 4, seed=61)
    model = BayesianLinearModel(4, alpha=alpha, sigma_l=0.33, sigma_g=0.17)
    model.learn(X, y).unlearn(X[::3], y[::3])
    buf = io.BytesIO()
    np.savez(buf, **model.to_arrays())
    buf.seek(0)
    with np.load(buf) as arrays:
        back = BayesianLinearModel.from_arrays(dict(arrays))
    for name in ("G", "b", "q", "compensation"):
        np.testing.assert_array_equal(getattr(back.stats, name), getattr(model.stats, name))
    assert (back.stats.yy, back.stats.n, back.stats.sy) == (
        model.stats.yy,
        model.stats.n,
        model.stats.sy,
    )
    assert (back.sigma_l, back.sigma_g) == (0.33, 0.17)
    np.testing.assert_array_equal(back.prior_precision(), model.prior_precision())
    np.testing.assert_array_equal(back.predict(X[:50])[1], model.predict(X[:50])[1])
    # the low-order parts survive too: the same further updates give the same bits
    back.unlearn(X, y).learn(X[::3], y[::3])
    model.unlearn(X, y).learn(X[::3], y[::3])
    np.testing.assert_array_equal(back.stats.G, model.stats.G)


# --- the median of threshold regressions ------------------------------------------------

THRESHOLDS = np.linspace(2.5, 11.5, 19)[1:-1]  # 17 thresholds 0.5 apart, not the service's
LABEL_RANGE = (2.5, 11.5)


def median_model(n_features: int, **kw) -> BayesianLinearModel:
    stats = SufficientStats.zeros(n_features, THRESHOLDS)
    return BayesianLinearModel(
        n_features, stats=stats, point="median", label_range=LABEL_RANGE, **kw
    )


def test_threshold_regressions_are_ridge_regressions_of_the_indicators_sharing_the_gram():
    """Each column of the cdf is the posterior mean of 1[y ≤ t] under the model's prior
    precision and noise, with the prior step 1[y0 ≤ t] on the constant weight: solved
    here with an explicit inverse per threshold, weights and a correlation weight on."""
    X, y, _ = make_data(500, 5, seed=71)
    w = np.random.default_rng(72).uniform(0.2, 2.0, 500)
    alpha = np.array([0.3, 0.5, 1.0, 2.0, 4.0])
    model = median_model(
        5,
        alpha=alpha,
        sigma_l=0.45,
        sigma_g=0.3,
        example_weight=0.4,
        prior_mean=5.2,
        constant_weights=[0],
    )
    model.learn(X, y, w)
    s2 = 0.45**2 + 0.3**2
    lam = np.diag(alpha) + 0.4 * (X.T * w) @ X / s2
    for j, t in enumerate(THRESHOLDS):
        m = np.zeros(5)
        m[0] = float(t >= 5.2)
        u = (y <= t).astype(float)
        expected = m + np.linalg.inv(lam) @ (0.4 * (X.T * w) @ (u - X @ m)) / s2
        np.testing.assert_allclose(model.posterior().cdf[:, j], expected, atol=1e-10)
    np.testing.assert_allclose(
        model.predict(X[:40])[0],
        reference_median(X[:40] @ model.posterior().cdf, model.posterior().cdf_grid),
        atol=2e-4,
    )


def test_the_median_picks_one_of_two_levels_where_the_mean_falls_between_them():
    """Labels at two levels (ln 10 000 a canopy, ln 65 535 a roof) with the same features:
    the mean serves neither; the median serves the more frequent level, to within a
    threshold spacing, and the median of a one-level group is that level."""
    rng = np.random.default_rng(73)
    n = 3000
    group = rng.random(n) < 0.5
    X = np.column_stack([np.ones(n), group.astype(float)])
    roof = rng.random(n) < 0.65
    y = np.where(group, np.where(roof, 11.09, 9.21), 4.0) + 0.05 * rng.normal(size=n)
    median = median_model(2, alpha=1e-3, sigma_l=0.5, sigma_g=0.2).learn(X, y)
    mean = BayesianLinearModel(2, alpha=1e-3, sigma_l=0.5, sigma_g=0.2).learn(X, y)
    cells = np.array([[1.0, 1.0], [1.0, 0.0]])
    mu_median, sd_median = median.predict(cells)
    mu_mean, sd_mean = mean.predict(cells)
    assert 9.9 < mu_mean[0] < 10.6  # between the levels, wrong for both
    assert abs(mu_median[0] - np.median(y[group])) < 0.5
    assert abs(mu_median[1] - np.median(y[~group])) < 0.5
    np.testing.assert_array_equal(sd_median, sd_mean)  # σ_p is the Gaussian model's


def test_an_untrained_median_model_serves_the_threshold_interval_of_its_prior_mean():
    """No examples: the cdf is the prior step at y0, so the median is the middle of the
    thresholds' interval holding y0 (the mean serves y0 itself); a prior mean of 0 (below
    every threshold) serves the bottom of the range."""
    model = median_model(3, prior_mean=5.2, constant_weights=[0])
    X = np.column_stack([np.ones(4), np.linspace(-1, 1, 4), np.zeros(4)])
    np.testing.assert_allclose(model.predict(X)[0], 5.25)
    zero = median_model(3, constant_weights=[0])
    np.testing.assert_allclose(zero.predict(X)[0], 2.5 + 0.25)


def test_unlearning_every_example_restores_the_median_models_prior():
    X, y, _ = make_data(400, 4, seed=74)
    model = median_model(
        4, alpha=0.5, sigma_l=0.4, sigma_g=0.2, prior_mean=4.1, constant_weights=[0]
    )
    before = model.predict(X[:20])[0]
    model.learn(X[:150], y[:150]).learn(X[150:], y[150:])
    assert np.abs(model.predict(X[:20])[0] - before).max() > 0.2
    for i in range(0, 400, 50):
        model.unlearn(X[i : i + 50], y[i : i + 50])
    np.testing.assert_allclose(model.stats.below, 0.0, atol=1e-12)
    np.testing.assert_allclose(model.predict(X[:20])[0], before, atol=1e-9)


def test_median_on_stored_int8_features_equals_the_median_on_decoded_ones():
    X, y, _ = make_data(300, 6, seed=75)
    model = median_model(6, alpha=0.3, sigma_l=0.4, sigma_g=0.25).learn(X[:80], y[:80])
    rng = np.random.default_rng(76)
    stored = rng.integers(-127, 128, (6, 61, 47)).astype(np.int8)
    scale, offset = rng.uniform(0.005, 0.02, 6), rng.uniform(-0.5, 0.5, 6)
    Q = stored.reshape(6, -1).T * scale + offset
    mu, sd = model.predict_stored(stored, scale, offset)
    dense_mu, dense_sd = model.predict(Q)
    np.testing.assert_allclose(mu.ravel(), dense_mu, atol=2e-4)
    np.testing.assert_allclose(sd.ravel(), dense_sd, rtol=2e-6)
    mean_only = model.predict_stored(stored, scale, offset, return_std=False)
    np.testing.assert_allclose(mean_only, mu, atol=1e-6)
    np.testing.assert_allclose(model.predict(Q, return_std=False), dense_mu, atol=1e-12)


def test_a_median_model_round_trips_and_statistics_saved_without_thresholds_serve_the_mean():
    X, y, _ = make_data(200, 4, seed=77)
    model = median_model(4, alpha=0.7, sigma_l=0.3, sigma_g=0.2).learn(X, y)
    back = BayesianLinearModel.from_arrays(model.to_arrays())
    assert back.point == "median" and back.label_range == LABEL_RANGE
    np.testing.assert_array_equal(back.stats.below, model.stats.below)
    np.testing.assert_array_equal(back.predict(X[:30])[0], model.predict(X[:30])[0])
    old = {k: v for k, v in model.to_arrays().items() if k not in ("thresholds", "below")}
    k = 4
    old["compensation"] = np.delete(old["compensation"], np.s_[k * k + 2 * k : -3])
    legacy = BayesianLinearModel.from_arrays(old)
    assert legacy.stats.thresholds.size == 0 and not legacy.serves_median
    mean = BayesianLinearModel(4, alpha=0.7, sigma_l=0.3, sigma_g=0.2).learn(X, y)
    np.testing.assert_allclose(legacy.predict(X[:30])[0], mean.predict(X[:30])[0], atol=1e-12)


def test_median_options_are_validated():
    with pytest.raises(ValueError, match="point must be one of"):
        BayesianLinearModel(2, point="mode")
    with pytest.raises(ValueError, match="label_range"):
        BayesianLinearModel(2, point="median")
    with pytest.raises(ValueError, match="enclose the thresholds"):
        median_model(2).__class__(
            2, stats=SufficientStats.zeros(2, THRESHOLDS), point="median", label_range=(3, 11)
        )
    with pytest.raises(ValueError, match="increasing"):
        SufficientStats.zeros(2, [3.0, 3.0])
    with pytest.raises(ValueError, match="other thresholds"):
        _ = SufficientStats.zeros(2, THRESHOLDS) + SufficientStats.zeros(2)


# --- per-cluster experts ---------------------------------------------------------------


def test_experts_posterior_equals_one_independent_regression_per_mixture_component():
    """With an isotropic prior the experts' Gram matrix is block diagonal, so the one
    regression on the expanded features equals a separate regression per component on the
    rows where that component's membership is largest."""
    rng = np.random.default_rng(11)
    X, y, _ = make_data(400, 5, seed=12)
    members = rng.dirichlet(np.ones(3), 400) * 2 - 1  # rescaled memberships in [-1, 1]
    stack = np.hstack([X, members])
    names = ("const", "a", "b", "c", "d", "gmm_0", "gmm_1", "gmm_2")
    fmap = FeatureMap(names, learner="experts")
    assert fmap.dim == 8 * 3 and fmap.weight_names[:3] == [
        "const@gmm_0",
        "const@gmm_1",
        "const@gmm_2",
    ]
    alpha, sigma_l, sigma_g = 0.6, 0.3, 0.2
    model = BayesianLinearModel(fmap.dim, alpha=alpha, sigma_l=sigma_l, sigma_g=sigma_g)
    model.learn(fmap(stack), y)
    mu, sd = model.predict(fmap(stack))
    winner = np.argmax(members, axis=1)
    for j in range(3):
        rows = winner == j
        ref = BayesianLinearModel(8, alpha=alpha, sigma_l=sigma_l, sigma_g=sigma_g)
        ref.learn(stack[rows], y[rows])
        np.testing.assert_allclose(model.posterior().mean[j::3], ref.posterior().mean, atol=1e-10)
        ref_mu, ref_sd = ref.predict(stack[rows])
        np.testing.assert_allclose(mu[rows], ref_mu, atol=1e-10)
        np.testing.assert_allclose(sd[rows], ref_sd, atol=1e-10)


def _three_noisy_components(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, FeatureMap]:
    """Stack rows (const, a, b, gmm_0..2), labels whose noise differs by component
    (0.1, 0.5, 2.0 ln cost) and each row's component; the experts map of the stack."""
    rng = np.random.default_rng(seed)
    n = 450
    X, _, _ = make_data(n, 3, seed=seed)
    comp = rng.integers(0, 3, n)
    members = np.eye(3)[comp] * 1.5 - 0.5 + 0.1 * rng.uniform(size=(n, 3))
    stack = np.hstack([X, members])
    slope = np.array([1.0, -1.0, 0.5])[comp]
    y = 3.0 + slope * X[:, 1] + np.array([0.1, 0.5, 2.0])[comp] * rng.standard_normal(n)
    fmap = FeatureMap(("const", "a", "b", "gmm_0", "gmm_1", "gmm_2"), learner="experts")
    return stack, y, comp, fmap


@pytest.mark.parametrize("prior_sigma_l", [None, 1.3])
def test_group_noise_gives_each_component_the_sigma_its_evidence_and_prior_choose(prior_sigma_l):
    """Reference per component: the dense evidence log N(y | 0, s²I + X A⁻¹ Xᵀ) of its rows
    plus the prior -½ν(log s² + s0²/s²) (s0² = mode² + σ_g², the mode σ_l or prior_sigma_l),
    maximised by scipy over σ_l; then one regression per component with that σ_l. The
    grouped model's σ_l, posterior, σ_p and evidence match."""
    stack, y, comp, fmap = _three_noisy_components(21)
    alpha, sigma_l, sigma_g, nu = 0.4, 0.7, 0.2, 15.0
    members, indicators = fmap.noise_groups()
    model = BayesianLinearModel(
        fmap.dim,
        alpha=alpha,
        sigma_l=sigma_l,
        sigma_g=sigma_g,
        group_noise=GroupNoise(members, indicators, prior_n=nu, prior_sigma_l=prior_sigma_l),
    )
    model.learn(fmap(stack), y)
    np.testing.assert_allclose(model.stats.q, fmap(stack).T @ y**2, rtol=1e-12)
    s0 = (sigma_l if prior_sigma_l is None else prior_sigma_l) ** 2 + sigma_g**2
    mu, sd = model.predict(fmap(stack))
    evidence = 0.0
    fitted = model.group_sigma_l()
    for j in range(3):
        rows = comp == j
        Xj, yj = stack[rows], y[rows]
        cov0 = Xj @ Xj.T / alpha

        def objective(t: float, Xj=Xj, yj=yj, cov0=cov0) -> float:
            s2 = np.exp(2 * t) + sigma_g**2
            ev = scipy.stats.multivariate_normal(np.zeros(len(yj)), cov0 + s2 * np.eye(len(yj)))
            return -(ev.logpdf(yj) - 0.5 * nu * (np.log(s2) + s0 / s2))

        best = scipy.optimize.minimize_scalar(
            objective,
            bounds=(np.log(1e-3), np.log(10)),
            method="bounded",
            options={"xatol": 1e-9},
        )
        np.testing.assert_allclose(fitted[j], np.exp(best.x), rtol=1e-4)
        ref = BayesianLinearModel(6, alpha=alpha, sigma_l=fitted[j], sigma_g=sigma_g).learn(Xj, yj)
        np.testing.assert_allclose(model.posterior().mean[j::3], ref.posterior().mean, atol=1e-9)
        ref_mu, ref_sd = ref.predict(Xj)
        np.testing.assert_allclose(mu[rows], ref_mu, atol=1e-9)
        np.testing.assert_allclose(sd[rows], ref_sd, atol=1e-9)
        evidence += ref.log_evidence()
    np.testing.assert_allclose(model.log_evidence(), evidence, rtol=1e-10)
    # the noisy component is predicted with a wide σ_p, the quiet one narrow
    assert fitted[0] < 0.4 < 1.5 < fitted[2]
    assert np.median(sd[comp == 2]) > 1.0 > 0.5 > np.median(sd[comp == 0])


def test_group_noise_falls_back_to_the_shared_sigma_where_it_cannot_be_fitted():
    """A component with no examples keeps σ_l; statistics saved before q existed (no q, a
    shorter compensation) load with q unknown and predict exactly as one shared σ_l; and
    an example with features in two groups is refused."""
    stack, y, comp, fmap = _three_noisy_components(5)
    groups = GroupNoise(*fmap.noise_groups())
    some = comp != 1
    model = BayesianLinearModel(fmap.dim, sigma_l=0.6, sigma_g=0.3, group_noise=groups)
    model.learn(fmap(stack[some]), y[some])
    assert model.group_sigma_l()[1] == 0.6
    model.group_noise = GroupNoise(*fmap.noise_groups(), prior_sigma_l=1.1)
    assert model.group_sigma_l()[1] == 1.1  # or the prior's own mode, when it has one
    model.group_noise = groups
    old = model.stats.to_arrays()
    k = fmap.dim
    del old["q"]
    old["compensation"] = np.delete(old["compensation"], np.s_[k * k + k : k * k + 2 * k])
    stats = SufficientStats.from_arrays(old)
    assert np.isnan(stats.q).all()
    legacy = BayesianLinearModel(k, sigma_l=0.6, sigma_g=0.3, stats=stats, group_noise=groups)
    shared = BayesianLinearModel(k, sigma_l=0.6, sigma_g=0.3).learn(fmap(stack[some]), y[some])
    assert legacy.group_sigma_l() is None
    np.testing.assert_allclose(legacy.predict(fmap(stack))[1], shared.predict(fmap(stack))[1])
    mixed = fmap(stack[:5])
    mixed[:, 1] = 1.0  # a second component's constant
    bad = BayesianLinearModel(k, group_noise=groups).learn(mixed, y[:5])
    with pytest.raises(ValueError, match="more than one group"):
        bad.posterior()
    assert FeatureMap(fmap.stack_names, learner="pooled").noise_groups() is None
    assert FeatureMap(fmap.stack_names, ("a", "gmm_0", "gmm_1"), "experts").noise_groups() is None


def test_an_example_weight_is_every_example_learned_with_that_weight():
    """example_weight w: the posterior is the dense weighted one (Λ = αI + w·XᵀX/s²), and
    the σ_l per group, evidence, ML-II and σ_p equal a model that learned every example
    with weight w; the stored statistics stay what was learned; and σ_p widens."""
    w = 0.0625
    X, y, _ = make_data(300, 5, seed=8)
    model = BayesianLinearModel(5, alpha=0.3, sigma_l=0.4, sigma_g=0.2, example_weight=w)
    model.learn(X, y)
    assert model.stats.n == 300 and model.data.n == pytest.approx(300 * w)
    mean, V = dense_posterior(X, y, np.full(300, w), 0.3, 0.4**2 + 0.2**2)
    np.testing.assert_allclose(model.posterior().mean, mean, rtol=1e-10)
    np.testing.assert_allclose(model.covariance(), V, rtol=1e-10)
    weighted = BayesianLinearModel(5, alpha=0.3, sigma_l=0.4, sigma_g=0.2)
    weighted.learn(X, y, np.full(300, w))
    np.testing.assert_allclose(model.log_evidence(), weighted.log_evidence(), rtol=1e-12)
    # ML-II's Brent search stops within 1e-7 in ln σ_l
    np.testing.assert_allclose(model.ml2_sigma_l(), weighted.ml2_sigma_l(), rtol=1e-6)
    stack, y3, comp, fmap = _three_noisy_components(4)
    groups = GroupNoise(*fmap.noise_groups())
    model = BayesianLinearModel(fmap.dim, alpha=0.5, group_noise=groups, example_weight=w)
    model.learn(fmap(stack), y3)
    weighted = BayesianLinearModel(fmap.dim, alpha=0.5, group_noise=groups)
    weighted.learn(fmap(stack), y3, np.full(len(y3), w))
    np.testing.assert_allclose(model.group_sigma_l(), weighted.group_sigma_l(), rtol=1e-6)
    np.testing.assert_allclose(model.log_evidence(), weighted.log_evidence(), rtol=1e-10)
    mu, sd = model.predict(fmap(stack))
    ref_mu, ref_sd = weighted.predict(fmap(stack))
    np.testing.assert_allclose(mu, ref_mu, atol=1e-6)
    np.testing.assert_allclose(sd, ref_sd, atol=1e-6)
    independent = BayesianLinearModel(fmap.dim, alpha=0.5, group_noise=groups)
    independent.learn(fmap(stack), y3)
    quiet = comp == 0
    assert np.all(sd[quiet] > 2 * independent.predict(fmap(stack[quiet]))[1])
    # the cached weighted statistics follow learning
    model.learn(fmap(stack[:10]), y3[:10])
    assert model.data.n == pytest.approx((len(y3) + 10) * w)
    back = BayesianLinearModel.from_arrays(model.to_arrays())
    assert back.example_weight == w
    with pytest.raises(ValueError, match="example_weight"):
        BayesianLinearModel(3, example_weight=0.0)


def test_a_median_with_a_noise_per_component_is_one_indicator_regression_per_component():
    """Experts with a σ_l per component: each component's cdf is the regression of its own
    rows' indicators with its own noise s_g² = σ_l,g² + σ_g² (explicit inverses), the
    median is that distribution's, and σ_p is the mean model's."""
    stack, y, comp, fmap = _three_noisy_components(23)
    groups = GroupNoise(*fmap.noise_groups())
    kw = {"alpha": 0.4, "sigma_l": 0.7, "sigma_g": 0.2, "group_noise": groups}
    median = median_model(fmap.dim, **kw).learn(fmap(stack), y)
    mean = BayesianLinearModel(fmap.dim, **kw).learn(fmap(stack), y)
    sig = median.group_sigma_l()
    np.testing.assert_allclose(sig, mean.group_sigma_l())
    U = (y[:, None] <= THRESHOLDS[None, :]).astype(float)
    cdf = median.posterior().cdf
    for g, idx in enumerate(groups.blocks):
        rows = comp == g
        X = fmap(stack[rows])[:, idx]
        s2 = sig[g] ** 2 + 0.2**2
        expected = np.linalg.inv(0.4 * np.eye(len(idx)) + X.T @ X / s2) @ X.T @ U[rows] / s2
        np.testing.assert_allclose(cdf[idx], expected, atol=1e-10)
    mu, sd = median.predict(fmap(stack))
    np.testing.assert_allclose(
        mu, reference_median(fmap(stack) @ cdf, median.posterior().cdf_grid), atol=2e-4
    )
    np.testing.assert_allclose(sd, mean.predict(fmap(stack))[1], rtol=1e-12)


def test_a_prior_mean_on_the_constant_is_the_dense_posterior_and_evidence_with_that_mean():
    """prior_mean y0 on the constant: β ~ N(m, A⁻¹) with m = y0·e_const; the posterior is
    Λ⁻¹(A m + Xᵀy/s²) and the evidence log N(y | X m, s²I + X A⁻¹ Xᵀ), both by hand (an
    n×n normal); untrained, every cell predicts y0 with the prior's σ_p; the statistics
    and the model's arrays keep what was learned and the mean."""
    alpha, sigma_l, sigma_g, y0 = 0.3, 0.4, 0.2, np.log(48.0)
    s2 = sigma_l**2 + sigma_g**2
    X, y, _ = make_data(120, 5, seed=31)
    hyper = dict(alpha=alpha, sigma_l=sigma_l, sigma_g=sigma_g)
    model = BayesianLinearModel(5, **hyper, prior_mean=y0, constant_weights=[0])
    untrained = BayesianLinearModel(5, **hyper)
    mu, sd = model.predict(X)
    np.testing.assert_allclose(mu, y0, rtol=1e-12)
    np.testing.assert_allclose(sd, untrained.predict(X)[1], rtol=1e-12)
    model.learn(X, y)
    m = np.zeros(5)
    m[0] = y0
    A = np.diag(np.full(5, alpha))
    lam = A + X.T @ X / s2
    np.testing.assert_allclose(
        model.posterior().mean, np.linalg.solve(lam, A @ m + X.T @ y / s2), rtol=1e-10
    )
    np.testing.assert_allclose(model.covariance(), np.linalg.inv(lam), rtol=1e-10)
    ref = scipy.stats.multivariate_normal(X @ m, s2 * np.eye(120) + X @ X.T / alpha)
    np.testing.assert_allclose(model.log_evidence(), ref.logpdf(y), rtol=1e-10)
    shifted = BayesianLinearModel(5, **hyper).learn(X, y - y0)
    # ML-II's Brent search stops within 1e-7 in ln σ_l: equal to that precision
    np.testing.assert_allclose(model.ml2_sigma_l(), shifted.ml2_sigma_l(), rtol=1e-6)
    np.testing.assert_allclose(model.stats.b, X.T @ y, rtol=1e-12)  # stats: what was learned
    back = BayesianLinearModel.from_arrays(model.to_arrays())
    assert back.prior_mean == y0 and back.constant_weights.tolist() == [0]
    np.testing.assert_allclose(back.posterior().mean, model.posterior().mean, rtol=1e-12)
    for bad in [dict(prior_mean=3.0), dict(prior_mean=3.0, constant_weights=[5])]:
        with pytest.raises(ValueError, match="constant_weights"):
            BayesianLinearModel(5, **bad)


@pytest.mark.parametrize("learner", ["seed", "experts", "pooled"])
def test_the_constant_weights_sum_to_one_in_every_example(learner):
    stack, _, _, _ = _three_noisy_components(5)
    fmap = FeatureMap(("const", "a", "b", "gmm_0", "gmm_1", "gmm_2"), learner=learner)
    ones = fmap.constant_weights()
    assert {"seed": 1, "experts": 3, "pooled": 1}[learner] == ones.size
    assert all(fmap.weight_names[j].startswith("const") for j in ones)
    np.testing.assert_array_equal(fmap(stack)[:, ones].sum(axis=1), 1.0)
    assert FeatureMap(fmap.stack_names, ("a", "gmm_0"), learner).constant_weights().size == 0


def test_a_prior_mean_with_a_noise_per_component_is_the_zero_mean_model_on_shifted_labels():
    """Experts with σ_l per component and an example weight: with prior_mean y0 every
    component's σ_l, the evidence and σ_p equal those of the zero-mean model learned on
    y − y0 (the shifted q per component), and μ is that model's plus y0 — the shift is
    applied to the weighted statistics exactly, also after unlearning."""
    stack, y, _, fmap = _three_noisy_components(9)
    groups = GroupNoise(*fmap.noise_groups(), prior_n=10.0)
    hyper = dict(alpha=0.5, sigma_l=0.6, sigma_g=0.3, group_noise=groups, example_weight=0.25)
    y0 = np.log(300.0)
    model = BayesianLinearModel(
        fmap.dim, **hyper, prior_mean=y0, constant_weights=fmap.constant_weights()
    )
    model.learn(fmap(stack), y).unlearn(fmap(stack[:40]), y[:40])
    ref = BayesianLinearModel(fmap.dim, **hyper).learn(fmap(stack[40:]), y[40:] - y0)
    # each σ_l is ML-II's, whose Brent search stops within 1e-7 in ln σ_l: equal to that
    # precision, and so are what σ_l enters (the evidence is stationary there)
    np.testing.assert_allclose(model.group_sigma_l(), ref.group_sigma_l(), rtol=1e-6)
    np.testing.assert_allclose(model.log_evidence(), ref.log_evidence(), rtol=1e-7)
    mu, sd = model.predict(fmap(stack))
    ref_mu, ref_sd = ref.predict(fmap(stack))
    np.testing.assert_allclose(mu, ref_mu + y0, atol=1e-6)
    np.testing.assert_allclose(sd, ref_sd, atol=1e-6)
    # the zero-mean model on the raw labels differs: the shift is not a no-op
    raw = BayesianLinearModel(fmap.dim, **hyper).learn(fmap(stack[40:]), y[40:])
    assert np.abs(raw.predict(fmap(stack))[0] - mu).max() > 1e-3


def test_correlated_example_weight_counts_one_example_per_correlation_square():
    assert correlated_example_weight(0.5, 2.0) == 1 / 16
    assert correlated_example_weight(1.0, 2.0) == 1 / 4
    assert correlated_example_weight(1.0, 0.5) == 1.0  # cells coarser than the correlation
    assert correlated_example_weight(0.5, 0.0) == 1.0  # 0: every cell independent
    for bad in [(0.0, 2.0), (0.5, -1.0), (0.5, float("nan"))]:
        with pytest.raises(ValueError):
            correlated_example_weight(*bad)


def test_pooled_experts_are_the_shared_bands_beside_the_experts():
    """The pooled map's columns are the bands themselves, then the experts' columns; so its
    regression equals one on [X, experts] built by hand, and with no example of a component
    yet that component predicts with the shared weights."""
    rng = np.random.default_rng(3)
    X, y, _ = make_data(300, 4, seed=4)
    members = rng.dirichlet(np.ones(2), 300) * 2 - 1
    stack = np.hstack([X, members])
    names = ("const", "a", "b", "c", "gmm_0", "gmm_1")
    pooled = FeatureMap(names, learner="pooled")
    experts = FeatureMap(names, learner="experts")
    assert pooled.dim == 6 + 6 * 2
    assert pooled.weight_names[:7] == [*names, "const@gmm_0"]
    np.testing.assert_array_equal(pooled(stack), np.hstack([stack, experts(stack)]))
    only_first = np.argmax(members, axis=1) == 0
    model = BayesianLinearModel(pooled.dim, alpha=0.5, sigma_l=0.3, sigma_g=0.2)
    model.learn(pooled(stack[only_first]), y[only_first])
    mean = model.posterior().mean
    unseen = stack[~only_first]
    np.testing.assert_allclose(model.predict(pooled(unseen))[0], unseen @ mean[:6], atol=1e-10)


def test_the_seed_feature_map_selects_the_used_bands_and_experts_need_memberships():
    stack = np.arange(12.0).reshape(3, 4)
    fmap = FeatureMap(("a", "b", "c", "gmm_0"), used=("c", "a"))
    np.testing.assert_array_equal(fmap(stack), stack[:, [2, 0]])
    assert fmap.dim == 2 and fmap.weight_names == ["c", "a"]
    with pytest.raises(ValueError, match="membership"):
        FeatureMap(("a", "b"), learner="experts")
