"""Mission predictions and snapshots against a dense computation by hand.

Reference: the features read from the scene's feature COG with rasterio (value = stored/127),
the mission's stored statistics, V = inv(diag(α) + G/s²), β̂ = V b/s², μ = Xβ̂ and
σ_p = sqrt(σ_l² + xᵀVx) with explicit inverses in float64. The service computes in float32,
so μ and σ_p agree to ~1e-5 (ln cost).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import rasterio
from affine import Affine
from missions_helpers import (
    DECODE_RTOL,
    HYPER,
    Grid,
    assert_stats_close,
    batch_at_cells,
    dense_posterior,
    dubai_image,
    feature_raster,
    ingest_dubai,
    random_log,
    reference_cdf,
    reference_examples,
    reference_from_ledger,
    window_features,
)
from rasterio.windows import Window

from mollsvc.costs import LOG_COST_THRESHOLDS
from mollsvc.errors import IncompatibleFeatureSet, InvalidParameters
from mollsvc.features import FeatureParams
from mollsvc.features.featureset import CONSTANT_BAND
from mollsvc.learning import BayesianLinearModel, SufficientStats
from mollsvc.service.missions import Hyperparameters, MissionService
from mollsvc.service.predictions import write_prediction_tif
from mollsvc.service.scenes import FeatureSetRegistry
from mollsvc.store import MissionStore
from tiles.errors import InvalidInput
from tiles.store import SceneStore

MU_ATOL = 2e-4  # ln cost; float32 GEMM against float64
CONFIDENCE_SIGMA = 0.42  # between the σ_p of well- and poorly-covered cells of these windows


def hyper_for(k: int) -> Hyperparameters:
    """Per-feature prior precisions (ARD-style), not the defaults."""
    alpha = np.linspace(0.2, 2.5, k).round(3).tolist()
    return Hyperparameters(
        alpha=alpha,
        sigma_l=HYPER.sigma_l,
        sigma_g=HYPER.sigma_g,
        max_range_m=HYPER.max_range_m,
        range_bucket_m=HYPER.range_bucket_m,
        confidence_sigma=CONFIDENCE_SIGMA,
    )


def labels_from_features(features: np.ndarray, log, grid: Grid, seed: int) -> np.ndarray:
    """Costs that depend on the imagery (brightness and saturation), so β̂ is not trivial."""
    rows = np.floor((grid.top - log.y) / grid.res).astype(int)
    cols = np.floor((log.x - grid.left) / grid.res).astype(int)
    x = features[rows, cols]
    y = 4.0 + 2.0 * x[:, 3] - 1.5 * x[:, 2] + 0.3 * np.random.default_rng(seed).normal(size=len(x))
    return np.exp(y)


def train(service, scene_name, features, grid, k, seed, n=300, prefix="t"):
    mission = service.create_mission(scene_name, hyper_for(k)).id
    log = random_log(grid, n, seed=seed, rows=(20, 300), cols=(30, 400), max_range=8.0)
    log.cost = labels_from_features(features, log, grid, seed)
    for b in log.batches([n // 2, n - n // 2], prefix):
        service.ingest(mission, b)
    return mission


def reference_prediction(stats, hyper: Hyperparameters, X: np.ndarray):
    beta, V = dense_posterior(stats, hyper.alpha, hyper.sigma_l**2 + hyper.sigma_g**2)
    mu = X @ beta
    sigma = np.sqrt(hyper.sigma_l**2 + np.einsum("...i,ij,...j->...", X, V, X))
    return mu, sigma


def expected_cost(mu: np.ndarray) -> np.ndarray:
    return np.clip(np.exp(np.clip(mu, math.log(16), math.log(65535))), 16, 65535)


@pytest.fixture(scope="module")
def setup(mission_scene, tmp_path_factory):
    """(service, scene, features, grid, trained mission id) on SQLite."""
    data_dir, scene = mission_scene
    url = f"sqlite:///{tmp_path_factory.mktemp('predict-db') / 'missions.db'}"
    service = MissionService(SceneStore(data_dir), MissionStore(url))
    fs_id = scene.manifest["default_feature_set"]
    features = feature_raster(scene, fs_id)
    grid = Grid.of(scene)
    mission = train(service, scene.name, features, grid, features.shape[-1], seed=51)
    return service, scene, features, grid, mission


def check_prediction(pred, stats, hyper, X) -> None:
    mu, sigma = reference_prediction(stats, hyper, X)
    valid = np.isfinite(mu)
    np.testing.assert_array_equal(np.isnan(pred.cost), ~valid)
    np.testing.assert_array_equal(np.isnan(pred.sigma), ~valid)
    np.testing.assert_allclose(pred.mu[valid], mu[valid], rtol=1e-5, atol=MU_ATOL)
    np.testing.assert_allclose(pred.sigma[valid], sigma[valid], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pred.cost[valid], expected_cost(mu[valid]), rtol=MU_ATOL)
    clear = valid & (np.abs(sigma - hyper.confidence_sigma) > 1e-4)
    np.testing.assert_array_equal(pred.confident[clear], sigma[clear] < hyper.confidence_sigma)
    assert not pred.confident[~valid].any()


@pytest.mark.parametrize(
    "window",
    [Window(150, 100, 160, 120), Window(-30, 500, 120, 80), Window(480, -10, 60, 40)],
    ids=["inside", "below-left corner outside", "top-right corner outside"],
)
def test_prediction_equals_the_dense_posterior_on_the_stored_features(setup, window):
    service, _, features, _, mission = setup
    record = service.missions.get(mission)
    pred = service.predict(mission, window)
    assert pred.model_version == record.version > 0
    X = window_features(features, window)
    check_prediction(pred, record.stats, service.hyper(record), X)
    valid = np.isfinite(X).all(axis=-1)
    if not valid.all():
        assert np.isnan(pred.cost[~valid]).all() and np.isfinite(pred.cost[valid]).all()
    assert 0 < pred.confident[valid].mean() < 1, "the window should mix confident cells"


def test_a_window_entirely_outside_the_scene_predicts_no_cost(setup):
    service, _, _, grid, mission = setup
    pred = service.predict(mission, Window(grid.width + 5, 0, 20, 10))
    assert pred.cost.shape == (10, 20)
    assert np.isnan(pred.cost).all() and not pred.confident.any()


def test_prediction_geotiff_has_cost_sigma_confidence_on_the_window_grid(setup, tmp_path):
    service, _, features, grid, mission = setup
    window = Window(-20, 30, 530, 520)  # crosses a 512-px block; 20 cols outside left, 1 right
    out = write_prediction_tif(service, mission, window, tmp_path / "prediction.tif")
    record = service.missions.get(mission)
    pred = service.predict(mission, window)
    with rasterio.open(out) as ds:
        assert ds.count == 3 and ds.descriptions == ("cost", "sigma", "confidence")
        assert ds.crs.to_epsg() == 32640
        assert (ds.width, ds.height) == (530, 520)
        left, top = grid.left - 20 * grid.res, grid.top - 30 * grid.res
        assert ds.transform.almost_equals(Affine(grid.res, 0, left, 0, -grid.res, top))
        cost, sigma, confidence = ds.read()
    X = window_features(features, window)
    valid = np.isfinite(X).all(axis=-1)
    assert valid[:514, 20:-1].all() and not valid[514:].any()
    assert not valid[:, :20].any() and not valid[:, -1].any()
    np.testing.assert_array_equal(np.isnan(cost), ~valid)
    np.testing.assert_allclose(cost[valid], pred.cost[valid], rtol=1e-6)
    np.testing.assert_allclose(sigma[valid], pred.sigma[valid], rtol=1e-6)
    np.testing.assert_array_equal(np.isnan(confidence), ~valid)
    np.testing.assert_array_equal(confidence[valid] == 1, pred.confident[valid])
    assert set(np.unique(confidence[valid]).tolist()) <= {0.0, 1.0}
    mu, _ = reference_prediction(record.stats, service.hyper(record), X)
    np.testing.assert_allclose(cost[valid], expected_cost(mu[valid]), rtol=MU_ATOL)


# --- the median -------------------------------------------------------------------------


def test_a_median_mission_serves_the_median_of_its_threshold_regressions(mission_scene, store_url):
    """Reference: the ledger's examples, their features read with rasterio, the indicator
    regressions 1[y ≤ t] at the cost module's thresholds solved with the dense V, and the
    median found by a search on the fine grid. σ_p is the mean model's; a snapshot and a
    fresh service (which verifies the statistics against a rebuild) serve the same."""
    data_dir, scene = mission_scene
    service = MissionService(SceneStore(data_dir), MissionStore(store_url))
    features = feature_raster(scene, scene.manifest["default_feature_set"])
    grid = Grid.of(scene)
    k = features.shape[-1]
    hyper = Hyperparameters(**{**hyper_for(k).to_dict(), "point_estimate": "median"})
    mission = service.create_mission(scene.name, hyper).id
    log = random_log(grid, 300, seed=52, rows=(20, 300), cols=(30, 400), max_range=8.0)
    log.cost = labels_from_features(features, log, grid, 52)
    service.ingest(mission, log.batch("median"))
    record = service.missions.get(mission)
    rows = service.missions.all_rows(mission)
    r, c = np.divmod(rows.cells, grid.width)
    X = features[r, c]
    ok = np.isfinite(X).all(axis=1)
    below = X[ok].T @ (rows.y[ok, None] <= LOG_COST_THRESHOLDS[None, :])
    np.testing.assert_allclose(record.stats.below, below, rtol=DECODE_RTOL, atol=1e-4)
    s2 = hyper.sigma_l**2 + hyper.sigma_g**2
    _, V = dense_posterior(record.stats, hyper.alpha, s2)
    # prior: a mean of 0 is below every threshold, so each regression's prior is 1 on the
    # constant band and 0 elsewhere
    names = service.feature_names(record)
    m = np.zeros((k, 1))
    m[names.index(CONSTANT_BAND)] = 1.0
    cdf = m + V @ (below - record.stats.G @ m) / s2
    window = Window(150, 100, 90, 70)
    W = window_features(features, window)
    valid = np.isfinite(W).all(axis=-1)
    grid_points = np.concatenate([[math.log(16)], LOG_COST_THRESHOLDS, [math.log(65535)]])
    pred = service.predict(mission, window)
    # the median is discontinuous where F stays near ½ over several thresholds, so the
    # float32 service is held to serving where the float64 reference F crosses ½
    F = reference_cdf(W[valid] @ cdf, grid_points, pred.mu[valid].astype(np.float64))
    np.testing.assert_allclose(F, 0.5, atol=1e-4)
    _, sigma = reference_prediction(record.stats, hyper, W)
    np.testing.assert_allclose(pred.sigma[valid], sigma[valid], rtol=1e-5, atol=1e-5)
    snap = service.predict_snapshot(service.snapshot(mission), scene.name, window)
    np.testing.assert_array_equal(snap.mu, pred.mu)
    fresh = MissionService(SceneStore(data_dir), MissionStore(store_url))
    np.testing.assert_allclose(fresh.predict(mission, window).mu, pred.mu, atol=1e-6)
    with pytest.raises(InvalidParameters, match="point_estimate one of mean, median"):
        Hyperparameters(point_estimate="mode")


# --- snapshots ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def other_scenes(mission_scene, shared_data):
    """(scene with the mission scene's feature set, scene with a feature set of its own)."""
    data_dir, scene = mission_scene
    registry = FeatureSetRegistry(data_dir)
    same = ingest_dubai(
        data_dir,
        "dubai-t2-3-same-fs",
        dubai_image(shared_data, 2, 3),
        (402000.0, 2790000.0),
        featureset=registry.load(scene.manifest["default_feature_set"]),
    )
    own = ingest_dubai(
        data_dir,
        "dubai-t2-5-own-fs",
        dubai_image(shared_data, 2, 5),
        (403000.0, 2790000.0),
        params=FeatureParams(mixture_components=2, mixture_samples=2000, seed=3),
    )
    return same, own


def test_a_saved_feature_set_is_read_from_its_file_once(mission_scene, monkeypatch):
    data_dir, scene = mission_scene
    registry = FeatureSetRegistry(data_dir)
    first = registry.load(scene.manifest["default_feature_set"])

    def unread(path):
        raise AssertionError(f"{path} read again")

    monkeypatch.setattr("mollsvc.service.scenes.load_feature_set_file", unread)
    assert registry.load(scene.manifest["default_feature_set"]) is first
    with pytest.raises(InvalidInput, match="no feature set"):
        registry.load("fs-000000000000")


@pytest.fixture
def snapshot_setup(mission_scene, store_url):
    data_dir, scene = mission_scene
    service = MissionService(SceneStore(data_dir), MissionStore(store_url))
    features = feature_raster(scene, scene.manifest["default_feature_set"])
    mission = train(service, scene.name, features, Grid.of(scene), features.shape[-1], seed=61)
    return service, scene, features, mission


def test_a_snapshot_predicts_on_another_scene_with_the_same_feature_set(
    snapshot_setup, other_scenes
):
    service, scene, _, mission = snapshot_setup
    same, _ = other_scenes
    fs_id = scene.manifest["default_feature_set"]
    assert same.manifest["default_feature_set"] == fs_id
    record = service.missions.get(mission)
    hyper = service.hyper(record)
    snap = service.snapshot(mission)
    meta, arrays = service.missions.snapshot(snap)
    assert meta["mission_id"] == mission and meta["featureset_id"] == fs_id
    assert meta["version"] == record.version
    # the frozen arrays are the mission's posterior at that version
    beta, V = dense_posterior(record.stats, hyper.alpha, hyper.sigma_l**2 + hyper.sigma_g**2)
    np.testing.assert_allclose(arrays["mean"], beta, rtol=1e-9, atol=1e-12)
    chol = arrays["chol"]
    np.testing.assert_allclose(np.linalg.inv(chol @ chol.T), V, rtol=1e-9, atol=1e-12)

    window = Window(-10, 40, 300, 200)
    by_hand_X = window_features(feature_raster(same, fs_id), window)
    frozen_V = np.linalg.inv(chol @ chol.T)
    mu = by_hand_X @ arrays["mean"]
    sigma = np.sqrt(
        float(arrays["sigma_l"]) ** 2
        + np.einsum("...i,ij,...j->...", by_hand_X, frozen_V, by_hand_X)
    )
    pred = service.predict_snapshot(snap, same.name, window)
    valid = np.isfinite(mu)
    assert not valid[:, :10].any() and valid[:, 10:].all()
    np.testing.assert_array_equal(np.isnan(pred.cost), ~valid)
    np.testing.assert_allclose(pred.mu[valid], mu[valid], rtol=1e-5, atol=MU_ATOL)
    np.testing.assert_allclose(pred.sigma[valid], sigma[valid], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(pred.cost[valid], expected_cost(mu[valid]), rtol=MU_ATOL)
    clear = valid & (np.abs(sigma - CONFIDENCE_SIGMA) > 1e-4)
    np.testing.assert_array_equal(pred.confident[clear], sigma[clear] < CONFIDENCE_SIGMA)
    assert pred.model_version == record.version


def test_a_snapshot_stays_frozen_while_its_mission_learns_on(snapshot_setup, other_scenes):
    service, scene, _, mission = snapshot_setup
    same, _ = other_scenes
    window = Window(100, 100, 64, 64)
    snap = service.snapshot(mission)
    before = service.predict_snapshot(snap, same.name, window)
    mission_before = service.predict(mission, window)
    log = random_log(Grid.of(scene), 1500, seed=62, rows=(300, 500), cols=(10, 300))
    service.ingest(mission, log.batch("more"))
    after = service.predict_snapshot(snap, same.name, window)
    np.testing.assert_array_equal(after.cost, before.cost)
    np.testing.assert_array_equal(after.sigma, before.sigma)
    assert after.model_version == before.model_version
    assert service.predict(mission, window).model_version > mission_before.model_version
    assert not np.allclose(service.predict(mission, window).cost, mission_before.cost)


def test_a_snapshot_on_its_own_scene_predicts_like_the_mission(snapshot_setup):
    service, scene, _, mission = snapshot_setup
    window = Window(0, 0, 200, 150)
    snap = service.predict_snapshot(service.snapshot(mission), scene.name, window)
    live = service.predict(mission, window)
    np.testing.assert_allclose(snap.cost, live.cost, rtol=1e-6)
    np.testing.assert_allclose(snap.sigma, live.sigma, rtol=1e-6)
    np.testing.assert_array_equal(snap.confident, live.confident)


def test_a_snapshot_on_a_scene_with_a_different_feature_set_is_refused(
    snapshot_setup, other_scenes
):
    service, scene, _, mission = snapshot_setup
    _, own = other_scenes
    assert own.manifest["default_feature_set"] != scene.manifest["default_feature_set"]
    snap = service.snapshot(mission)
    with pytest.raises(IncompatibleFeatureSet, match="feature set"):
        service.predict_snapshot(snap, own.name, Window(0, 0, 32, 32))


# --- alignment offset --------------------------------------------------------------------


def test_an_alignment_offset_reads_the_features_of_the_shifted_cells(mission_scene, tmp_path):
    """Offset 1 m east, 0.5 m south: the imagery of vehicle cell (r, c) is cell (r + 1, c + 2);
    a cell whose shifted imagery is off the scene cannot be learned."""
    data_dir, scene = mission_scene
    service = MissionService(SceneStore(data_dir), MissionStore(f"sqlite:///{tmp_path / 'm.db'}"))
    mission = service.create_mission(scene.name, HYPER).id
    with service.missions.transaction(mission) as txn:
        txn.save(txn.record.evolve(offset_x=1.0, offset_y=-0.5))
    grid = Grid.of(scene)
    features = feature_raster(scene, scene.manifest["default_feature_set"])
    shifted = np.full_like(features, np.nan)
    shifted[:-1, :-2] = features[1:, 2:]

    log = random_log(grid, 600, seed=81, rows=(100, 140), cols=(100, 140))
    service.ingest(mission, log.batch("aligned"))
    expected = reference_examples(grid, log, HYPER.max_range_m, HYPER.range_bucket_m)
    stats = service.missions.get(mission).stats
    assert_stats_close(stats, reference_from_ledger(shifted, expected), DECODE_RTOL)

    edge = batch_at_cells(grid, "edge", [50, 60], [grid.width - 1, grid.width - 2], 40.0, 1.0)
    result = service.ingest(mission, edge)
    assert (result.rejected["outside_scene"], result.new_cells) == (2, 0)

    window = Window(90, 90, 60, 60)
    pred = service.predict(mission, window)
    check_prediction(pred, stats, HYPER, window_features(shifted, window))


@pytest.mark.parametrize(
    ("component_noise", "correlated", "prior_cost"),
    [(False, False, None), (True, False, None), (True, True, None), (True, True, 300.0)],
)
def test_an_experts_mission_predicts_the_closed_form_posterior_of_per_component_features(
    mission_scene, tmp_path, component_noise, correlated, prior_cost
):
    """The ledger by hand, each example's features expanded by hand (feature b of
    component j at weight b·c + j, where j is the largest membership), then the dense
    posterior: the service's prediction matches it. With a noise per component (and no
    prior weight on it), component j's σ_l is the ML-II σ_l of a separate regression on its
    own examples, and the dense posterior weighs each example by its component's noise.
    With labels correlated over 4 cells (correlation_m), every example weighs 1/16 in
    both. With a prior cost, every component's constant has the prior mean ln(prior_cost):
    the dense posterior is V(A·m + Φᵀy/s²), and each σ_l that of the labels less it."""
    data_dir, scene = mission_scene
    service = MissionService(SceneStore(data_dir), MissionStore(f"sqlite:///{tmp_path}/m.db"))
    fs_id = scene.manifest["default_feature_set"]
    features = feature_raster(scene, fs_id)
    names = service.featuresets.load(fs_id).names
    grid, k = Grid.of(scene), features.shape[-1]
    members = [i for i, n in enumerate(names) if n.startswith("gmm_")]
    c = len(members)
    hyper = Hyperparameters(
        alpha=0.8,
        sigma_l=0.4,
        sigma_g=0.3,
        learner="experts",
        component_noise=component_noise,
        noise_prior_n=0.0,
        correlation_m=4 * grid.res if correlated else 0.0,
        prior_cost=prior_cost,
    )
    y0 = 0.0 if prior_cost is None else np.log(prior_cost)
    w = 1 / 16 if correlated else 1.0
    mission = service.create_mission(scene.name, hyper).id
    log = random_log(grid, 300, seed=61, rows=(20, 300), cols=(30, 400), max_range=8.0)
    log.cost = labels_from_features(features, log, grid, 61)
    for b in log.batches([150, 150], "e"):
        service.ingest(mission, b)

    def by_hand(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        out, comp = np.zeros((len(X), k * c)), np.zeros(len(X), np.int64)
        for i, x in enumerate(X):
            comp[i] = j = int(np.argmax(x[members]))
            for band in range(k):
                out[i, band * c + j] = x[band]
        return out, comp

    ledger = reference_examples(grid, log, hyper.max_range_m, hyper.range_bucket_m)
    cells = np.array(sorted(ledger), np.int64)
    y = np.array([np.mean(ledger[cell][1]) for cell in cells])
    X = features.reshape(-1, k)[cells]
    ok = np.isfinite(X).all(axis=1)
    Phi, comp = by_hand(X[ok])
    var_l = np.full(c, hyper.sigma_l**2)
    if component_noise:
        for j in range(c):
            rows = comp == j
            if rows.any():
                one = BayesianLinearModel(k, alpha=hyper.alpha, sigma_g=hyper.sigma_g)
                one.learn(X[ok][rows], y[ok][rows] - y0, np.full(int(rows.sum()), w))
                var_l[j] = one.ml2_sigma_l() ** 2
        assert np.ptp(var_l**0.5) > 0.1  # the components differ: the test can tell them apart
        sigmas = service.summary(mission)["component_sigma_l"]
        np.testing.assert_allclose(sigmas, var_l**0.5, rtol=1e-5, atol=1e-6)
    s2 = (var_l[comp] + hyper.sigma_g**2) / w
    V = np.linalg.inv(hyper.alpha * np.eye(k * c) + Phi.T @ (Phi / s2[:, None]))
    m = np.zeros(k * c)
    m[names.index("const") * c + np.arange(c)] = y0
    beta = V @ (hyper.alpha * m + Phi.T @ (y[ok] / s2))
    summary = service.summary(mission)
    assert summary["independent_examples"] == pytest.approx(summary["examples"] * w, abs=0.05)
    window = Window(150, 100, 60, 40)
    Xw = window_features(features, window).reshape(-1, k)
    pred = service.predict(mission, window)
    valid = np.isfinite(Xw).all(axis=1)
    Pw, comp_w = by_hand(Xw[valid])
    mu = Pw @ beta
    sigma = np.sqrt(var_l[comp_w] + np.einsum("ij,jk,ik->i", Pw, V, Pw))
    np.testing.assert_allclose(pred.mu.reshape(-1)[valid], mu, rtol=1e-5, atol=MU_ATOL)
    np.testing.assert_allclose(pred.sigma.reshape(-1)[valid], sigma, rtol=1e-5, atol=1e-5)
    assert len(service.summary(mission)["weights"]) == k * c
    frozen = service.predict_snapshot(service.snapshot(mission), scene.name, window)
    np.testing.assert_allclose(frozen.sigma, pred.sigma, rtol=1e-6)  # keeps the noise it had
    if component_noise:  # statistics saved before q existed are completed on first open
        with service.missions.transaction(mission) as txn:
            arrays = txn.record.stats.to_arrays()
            del arrays["q"]
            txn.save(txn.record.evolve(stats=SufficientStats.from_arrays(arrays)))
        assert np.isnan(service.missions.get(mission).stats.q).all()
        fresh = MissionService(SceneStore(data_dir), MissionStore(f"sqlite:///{tmp_path}/m.db"))
        again = fresh.summary(mission)["component_sigma_l"]
        np.testing.assert_allclose(again, var_l**0.5, rtol=1e-5, atol=1e-6)


def test_an_untrained_mission_predicts_its_prior_cost_not_the_cheapest(mission_scene, tmp_path):
    """With prior_cost, a mission that has learned nothing predicts that cost on every cell
    with features (as first proposed, ln cost 0: the cheapest cost, 16); the prior cost must
    lie in the cost range and needs the constant band among the features used."""
    data_dir, scene = mission_scene
    service = MissionService(SceneStore(data_dir), MissionStore(f"sqlite:///{tmp_path}/m.db"))
    window = Window(150, 100, 60, 40)
    for learner in ("seed", "experts", "pooled"):
        prior = service.create_mission(scene.name, Hyperparameters(learner=learner, prior_cost=48))
        zero = service.create_mission(scene.name, Hyperparameters(learner=learner))
        pred, pred0 = service.predict(prior.id, window), service.predict(zero.id, window)
        valid = np.isfinite(pred.cost)
        assert valid.mean() > 0.9
        np.testing.assert_allclose(pred.cost[valid], 48.0, rtol=1e-5)
        np.testing.assert_allclose(pred0.cost[valid], 16.0, rtol=1e-5)
        np.testing.assert_allclose(pred.sigma[valid], pred0.sigma[valid], rtol=1e-6)
        assert service.hyper(service.mission(prior.id)).prior_cost == 48
    for bad in (1.0, 1e6, float("nan")):
        with pytest.raises(InvalidParameters, match="prior_cost"):
            Hyperparameters(prior_cost=bad)
    names = service.featuresets.load(scene.manifest["default_feature_set"]).names
    no_constant = [n for n in names if n != "const"]
    with pytest.raises(InvalidParameters, match="constant band"):
        service.create_mission(scene.name, Hyperparameters(features=no_constant, prior_cost=48))


def test_a_mission_on_kept_features_keeps_the_constant_its_prior_cost_sits_on(
    mission_scene, tmp_path
):
    """`mission_on_features` (feature selection's new mission): the kept bands with their
    own alpha each; with a prior cost the constant stays even when ARD dropped it."""
    data_dir, scene = mission_scene
    service = MissionService(SceneStore(data_dir), MissionStore(f"sqlite:///{tmp_path}/m.db"))
    names = list(service.featuresets.load(scene.manifest["default_feature_set"]).names)
    alpha = [0.1 * (i + 1) for i in range(len(names))]
    kept = names[:3]
    for prior_cost, expected in ((None, kept), (48.0, [*kept, "const"])):
        hyper = Hyperparameters(alpha=alpha, prior_cost=prior_cost)
        source = service.create_mission(scene.name, hyper)
        created = service.mission_on_features(source.id, kept)
        assert service.feature_names(created) == expected
        new = service.hyper(created)
        assert new.alpha == [alpha[names.index(n)] for n in expected]
        assert new.prior_cost == prior_cost
