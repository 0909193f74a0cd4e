"""The experiment commands on small real inputs write valid JSON and PNG plots."""

from __future__ import annotations

import json
from argparse import Namespace

import numpy as np
import pytest
from PIL import Image

from api.cli import main
from mollsvc.cli_experiments import ELEVATION_CONFIDENCE_SIGMA, apply_scene_defaults
from mollsvc.service.missions import MissionService


def lidar_tile(shared_data, tile: str) -> tuple[str, str, str]:
    """DSM, DTM and class raster of an IGN LiDAR HD tile gridded at 2.5 m."""
    folder = shared_data / "ign_lidarhd"
    return tuple(str(folder / f"derived_{tile}_{k}_2p5m.tif") for k in ("dsm", "dtm", "cls"))


def lidar_scene(shared_data, tile: str) -> list[str]:
    """The options giving an IGN LiDAR HD tile as a labelled scene of elevation only."""
    dsm, dtm, labels = lidar_tile(shared_data, tile)
    legend = str(shared_data / "ign_lidarhd" / "classes.json")
    return ["--dsm", dsm, "--dtm", dtm, "--labels", labels, "--legend", legend]


def dubai_grid(shared_data) -> list[str]:
    """The Dubai legend and the grid to assign to its (not georeferenced) images."""
    legend = str(shared_data / "dubai" / "legend.json")
    grid = ["--pixel-size", "0.5", "--origin", "300000,2700000", "--crs", "EPSG:32640"]
    return ["--legend", legend, *grid]


def test_table1_on_the_sample_scene(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["experiment", "table1", "--data-dir", str(tmp_path / "data"), "--out", str(out)]
    assert main([*argv, "--courses", "1", "--min-distance", "80", "--max-distance", "120"]) == 0
    printed = capsys.readouterr().out
    assert "time (s, median)" in printed
    report = json.loads((out / "table1.json").read_text())
    assert report["scene"] == "dubai-sample" and len(report["courses"]) == 1
    assert {"perception", "moll", "oracle"} <= report["median"].keys()
    assert (report["component_noise"], report["confidence_sigma"]) == (True, 1.0)
    assert (report["noise_prior_n"], report["noise_prior_sigma_l"]) == (20.0, None)
    assert report["correlation_m"] == 2.0 and report["risk_z"] == 0.0
    assert report["prior_cost"] == 48.0 and report["patch_radius_m"] == 75.0
    assert report["point_estimate"] == "mean"
    assert (report["far_radius_m"], report["far_resolution_m"], report["far_every_s"]) == (
        1000.0,
        2.5,
        10.0,
    )
    assert report["learner"] == "experts"  # the learner of the "moll" column
    with Image.open(out / "dubai-sample-course-0.png") as image:
        assert image.format == "PNG"


def test_table1_drives_missions_with_the_noise_and_confidence_it_is_given(tmp_path, capsys):
    """--shared-noise, --confidence-sigma and the noise prior reach every MOLL mission;
    --correlation-m, --prior-cost and --point-estimate the experts one only (the seed
    learner stays as first proposed)."""
    data = tmp_path / "data"
    argv = ["experiment", "table1", "--data-dir", str(data), "--out", str(tmp_path / "out")]
    extra = ["--shared-noise", "--confidence-sigma", "1.5", "--min-distance", "80"]
    extra += ["--noise-prior-n", "500", "--noise-prior-sigma-l", "0.9", "--correlation-m", "3"]
    extra += ["--prior-cost", "100", "--far-radius", "300", "--far-resolution", "2"]
    extra += ["--recheck-odds", "3", "--point-estimate", "median"]
    assert main([*argv, "--courses", "1", "--max-distance", "120", *extra]) == 0
    report = json.loads((tmp_path / "out" / "table1.json").read_text())
    assert (report["far_radius_m"], report["far_resolution_m"]) == (300.0, 2.0)
    assert report["recheck_odds"] == 3.0
    store = MissionService.open(str(data)).missions
    params = [store.get(m).params for m in store.ids()]
    assert sorted(p["learner"] for p in params) == ["experts", "seed"]
    assert all(not p["component_noise"] and p["confidence_sigma"] == 1.5 for p in params)
    assert all((p["noise_prior_n"], p["noise_prior_sigma_l"]) == (500, 0.9) for p in params)
    assert {p["learner"]: p["correlation_m"] for p in params} == {"experts": 3.0, "seed": 0.0}
    assert {p["learner"]: p["prior_cost"] for p in params} == {"experts": 100.0, "seed": None}
    assert {p["learner"]: p["point_estimate"] for p in params} == {
        "experts": "median",
        "seed": "mean",
    }
    assert report["point_estimate"] == "median"
    # a bad value is refused before anything is driven (or the scene ingested)
    assert main([*argv, "--data-dir", str(tmp_path / "other"), "--noise-prior-n", "-1"]) == 2
    assert "noise_prior_n" in capsys.readouterr().err
    assert main([*argv, "--data-dir", str(tmp_path / "other"), "--correlation-m", "-2"]) == 2
    assert "correlation_m" in capsys.readouterr().err
    assert main([*argv, "--data-dir", str(tmp_path / "other"), "--prior-cost", "3"]) == 2
    assert "prior_cost" in capsys.readouterr().err
    assert main([*argv, "--data-dir", str(tmp_path / "other"), "--patch-radius", "0"]) == 2
    assert "--patch-radius must be > 0 m" in capsys.readouterr().err
    assert main([*argv, "--data-dir", str(tmp_path / "other"), "--recheck-odds", "-1"]) == 2
    assert "--recheck-odds must be in [0, 10) nats" in capsys.readouterr().err
    assert main([*argv, "--data-dir", str(tmp_path / "other"), "--far-radius", "60"]) == 2
    assert "must exceed --patch-radius" in capsys.readouterr().err
    assert not (tmp_path / "other").exists()
    # the patches' reach is checked against the scene's cells (0.5 m; 2.5 m pixels: 5 cells)
    assert main([*argv, "--patch-radius", "300", "--far-radius", "400"]) == 2
    assert "--patch-radius must be in (0, 250] m on 0.5 m cells" in capsys.readouterr().err
    assert main([*argv, "--far-radius", "1300", "--far-resolution", "2.5"]) == 2
    assert "--far-radius must be ≤ 1250 m at 2.5 m pixels" in capsys.readouterr().err


def test_learning_curve_with_a_hand_trained_baseline_from_another_scene(
    tmp_path, capsys, shared_data
):
    tile = shared_data / "dubai" / "tile_5"
    if not tile.is_dir():
        pytest.skip(f"{tile} not found")
    out = tmp_path / "out"
    argv = [
        "experiment",
        "learning-curve",
        "--data-dir",
        str(tmp_path / "data"),
        "--out",
        str(out),
        *dubai_grid(shared_data),
        "--train",
        str(tile / "images" / "image_part_001.jpg"),
        str(tile / "masks" / "image_part_001.png"),
        "--minutes",
        "0.5",
        "--every",
        "10",
    ]
    assert main(argv) == 0
    report = json.loads((out / "dubai-sample-learning-curve.json").read_text())
    assert report["times_s"][0] == 0 and len(report["times_s"]) == len(report["moll_mae"]) >= 3
    assert 0 < report["oracle_mae"] < report["constant_mae"]
    assert 0 < report["oracle_learner_mae"] < report["constant_mae"]  # the experts' batch fit
    assert report["hand_trained_mae"] > 0
    # every reference is also scored on MOLL's own unsensed cells at every time: at 0 s
    # nothing is sensed yet, so that is its score on every cell
    unsensed = report["unsensed_mae"]
    assert set(unsensed) == {"oracle", "oracle_learner", "constant", "hand_trained"}
    for key, values in unsensed.items():
        assert len(values) == len(report["times_s"])
        assert values[0] == pytest.approx(report[f"{key}_mae"])
    assert report["unsensed_cells"][-1] < report["unsensed_cells"][0]
    assert unsensed["hand_trained"][-1] != unsensed["hand_trained"][0]
    with Image.open(out / "dubai-sample-learning-curve.png") as image:
        assert image.format == "PNG"
    assert "MOLL" in capsys.readouterr().out


def test_alignment_experiment_reports_the_search_against_a_control_and_the_error_change(
    tmp_path, capsys
):
    out = tmp_path / "out"
    argv = ["experiment", "alignment", "--data-dir", str(tmp_path / "data"), "--out", str(out)]
    assert main([*argv, "--minutes", "1", "--min-distance", "100"]) == 0
    report = json.loads((out / "dubai-sample-alignment.json").read_text())
    assert report["imposed_offset_m"] == [-3.85, 4.9]
    assert report["imposed_on_cells_m"] == [-4.0, 5.0]  # whole 0.5 m cells
    assert len(report["best_offset_m"]) == 2 and report["n_examples"] > 1000
    expected = np.add(report["imposed_on_cells_m"], report["control"]["best_offset_m"])
    np.testing.assert_allclose(report["error_m"], np.subtract(report["best_offset_m"], expected))
    assert report["mae_before"] > 0 and report["mae_after"] > 0
    assert report["median_error_before"] > 0 and report["median_error_after"] > 0
    assert report["within_one_step"] == bool(np.all(np.abs(report["error_m"]) <= 0.5))
    assert report["searched_extents_m"][0] == 6.0
    # both drives are the experiments' MOLL learner, as recorded
    assert report["learner"] == "experts" and report["correlation_m"] == 2.0
    service = MissionService.open(str(tmp_path / "data"), None, 64 << 20)
    for mission in (report["mission"], report["control"]["mission"]):
        assert service.summary(mission)["hyperparameters"]["learner"] == "experts"
    with Image.open(out / "dubai-sample-alignment.png") as image:
        assert image.format == "PNG"
    printed = capsys.readouterr().out
    assert "control (nothing imposed)" in printed and "error on unsensed cells" in printed


def test_alignment_searches_wider_when_the_best_shift_is_on_the_border(tmp_path):
    out = tmp_path / "out"
    argv = ["experiment", "alignment", "--data-dir", str(tmp_path / "data"), "--out", str(out)]
    argv += ["--west", "0", "--north", "10", "--no-control", "--minutes", "4"]
    assert main([*argv, "--min-distance", "100"]) == 0
    report = json.loads((out / "dubai-sample-alignment.json").read_text())
    assert report["imposed_on_cells_m"] == [0.0, 10.0]  # beyond the default ±6 m grid
    assert report["searched_extents_m"] == [6.0, 12.5]  # on its border: searched again
    assert report["grid"]["extent_m"] == 12.5
    # found there: beyond the first grid's border, at the imposed shift up to the labels'
    # own offset from the imagery, which this drive (no control) does not measure — the
    # control drives on this scene found it at up to 1.44 m per axis (README, Alignment)
    best = np.array(report["best_offset_m"])
    assert best[1] > 6.0 + report["grid"]["step_m"]
    np.testing.assert_allclose(best, [0.0, 10.0], atol=1.5)


def test_feature_selection_experiment_compares_full_and_ard_subset(tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["experiment", "feature-selection", "--data-dir", str(tmp_path / "data")]
    assert main([*argv, "--out", str(out), "--minutes", "0.5", "--min-distance", "100"]) == 0
    report = json.loads((out / "dubai-sample-feature-selection.json").read_text())
    full, ard = report["models"]["full"], report["models"]["ard"]
    assert set(ard["features"]) <= set(full["features"]) and 0 < ard["k"] <= full["k"]
    assert full["mae_unsensed"] > 0 and ard["mae_unsensed"] > 0
    with Image.open(out / "dubai-sample-feature-selection.png") as image:
        assert image.format == "PNG"
    assert "MAE on unsensed cells" in capsys.readouterr().out


def test_prior_maps_are_scored_as_served_clipped_to_the_cost_range():
    from mollsvc.costs import LOG_COST_MAX, LOG_COST_MIN
    from mollsvc.sim.learning_curve import log_errors, mae

    truth = np.array([LOG_COST_MAX, LOG_COST_MIN, 3.0, 3.0])
    predicted = np.array([LOG_COST_MAX + 9.0, LOG_COST_MIN - 2.0, 4.5, np.nan])
    where = np.array([True, True, True, True])
    np.testing.assert_allclose(log_errors(predicted, truth, where), [0.0, 0.0, 1.5])
    assert mae(predicted, truth, where) == 0.5
    assert np.isnan(mae(predicted, truth, np.zeros(4, bool)))


def test_the_oracle_batch_fit_in_chunks_equals_the_closed_form_ridge_solution():
    """Mapped and accumulated a few cells at a time, the batch fit is the ridge regression
    β = (XᵀX/σ² + αI)⁻¹ Xᵀy/σ² on every finite cell, here with the pooled feature map."""
    from mollsvc.learning import FeatureMap
    from mollsvc.sim.learning_curve import oracle_log_cost

    rng = np.random.default_rng(5)
    names = ("a", "b", "gmm_0", "gmm_1", "const")
    features = rng.uniform(-1, 1, (9, 11, 5))
    features[..., -1] = 1.0
    features[2, 3, 0] = np.nan  # a cell without features: no prediction
    truth = rng.normal(3.0, 1.0, (9, 11))
    fmap = FeatureMap(names, learner="pooled")
    got = oracle_log_cost(features, truth, 0.1, 0.74, fmap=fmap, chunk=7)
    flat, ok = features.reshape(-1, 5), np.isfinite(features.reshape(-1, 5)).all(axis=1)
    X = fmap(flat[ok])
    beta = np.linalg.solve(
        X.T @ X / 0.74 + 0.1 * np.eye(X.shape[1]), X.T @ truth.ravel()[ok] / 0.74
    )
    want = np.full(flat.shape[0], np.nan)
    want[ok] = X @ beta
    np.testing.assert_allclose(got.ravel(), want, atol=1e-9)
    assert np.isnan(got[2, 3])


def test_experiments_fit_the_mixture_size_asked_for(tmp_path, capsys):
    from mollsvc.service.missions import MissionService

    data = tmp_path / "data"
    argv = ["experiment", "table1", "--data-dir", str(data), "--out", str(tmp_path / "out")]
    short = ["--courses", "1", "--min-distance", "80", "--max-distance", "120"]
    assert main([*argv, *short, "--mixture-components", "3", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scene"] == "dubai-sample-gmm3"  # its own scene beside the default one
    service = MissionService.open(data, None, 1 << 20)
    fs_id = service.scenes.open("dubai-sample-gmm3").manifest["default_feature_set"]
    names = service.featuresets.load(fs_id).names
    assert [n for n in names if n.startswith("gmm_")] == ["gmm_0", "gmm_1", "gmm_2"]
    assert main([*argv, *short, "--mixture-components", "0"]) == 2
    assert "--mixture-components must be ≥ 1" in capsys.readouterr().err


def test_a_scene_given_as_files_is_not_reused_with_another_mixture_size(
    tmp_path, capsys, shared_data
):
    tile = shared_data / "dubai" / "tile_5"
    if not tile.is_dir():
        pytest.skip(f"{tile} not found")
    argv = [
        "experiment",
        "table1",
        "--data-dir",
        str(tmp_path / "data"),
        "--out",
        str(tmp_path / "out"),
        "--image",
        str(tile / "images" / "image_part_001.jpg"),
        "--labels",
        str(tile / "masks" / "image_part_001.png"),
        *dubai_grid(shared_data),
        "--courses",
        "1",
        "--min-distance",
        "60",
        "--max-distance",
        "90",
    ]
    assert main(argv) == 0
    capsys.readouterr()
    assert main([*argv, "--mixture-components", "4"]) == 2
    err = capsys.readouterr().err
    from mollsvc.features import FeatureParams

    held = FeatureParams.mixture_components
    assert f"scene image_part_001 is there with {held} mixture components, not 4" in err
    assert main([*argv, "--context-m", "2"]) == 2
    assert "with [] context windows (m), not [2.0]" in capsys.readouterr().err
    # height steps are features of elevation: imagery holds none, so asking for others is
    # the same scene (the run goes ahead)
    assert main([*argv, "--height-steps", "1"]) == 0


def test_context_windows_that_cannot_be_computed_are_refused_before_any_ingest(tmp_path, capsys):
    data = tmp_path / "data"
    argv = ["experiment", "table1", "--data-dir", str(data), "--out", str(tmp_path / "out")]
    assert main([*argv, "--context-m", "5"]) == 2  # the 5 m window is already there
    assert "window_m" in capsys.readouterr().err
    assert main([*argv, "--context-m", "2,2"]) == 2
    assert "distinct" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*argv, "--context-m", "wide"])
    assert "metres separated by commas" in capsys.readouterr().err
    assert list(MissionService.open(str(data)).scenes.names()) == []  # nothing ingested


def test_table1_on_a_lidar_scene_of_elevation_only(tmp_path, capsys, shared_data):
    """A georeferenced LiDAR class raster with its DSM and DTM, no imagery: the scene is
    ingested from the elevation, the classes get the default table's LiDAR costs, MOLL
    learns with `seed`, and the course plot is drawn on the DSM."""
    out = tmp_path / "out"
    argv = ["experiment", "table1", "--data-dir", str(tmp_path / "data"), "--out", str(out)]
    lidar = lidar_scene(shared_data, "0292_6833")
    argv += [*lidar, "--courses", "1", "--min-distance", "60", "--max-distance", "100"]
    assert main(argv) == 0
    report = json.loads((out / "table1.json").read_text())
    assert report["scene"] == "derived_0292_6833_dsm_2p5m"
    assert all(report["courses"][0][m]["finished"] for m in ("perception", "moll", "oracle"))
    # on elevation alone MOLL drives the seed's linear learner by default (no second column),
    # trusting σ_p < 5, and the mission is created so
    assert report["learner"] == "seed" and set(report["median"]) == {"perception", "moll", "oracle"}
    assert report["confidence_sigma"] == ELEVATION_CONFIDENCE_SIGMA == 5.0
    store = MissionService.open(str(tmp_path / "data")).missions
    assert [store.get(m).params["confidence_sigma"] for m in store.ids()] == [5.0]
    scene = MissionService.open(str(tmp_path / "data")).scenes.open(report["scene"])
    assert {"dsm", "dtm"} <= set(scene.layers) and "image" not in scene.layers
    with Image.open(out / "derived_0292_6833_dsm_2p5m-course-0.png") as image:
        assert image.format == "PNG"
    assert main([*argv[:6], *lidar[:2]]) == 2  # elevation without labels
    assert "needs --labels and --legend" in capsys.readouterr().err
    featureset = MissionService.open(str(tmp_path / "data")).featuresets.load(
        scene.manifest["default_feature_set"]
    )
    assert featureset.raw_names[-6:] == tuple(f"hag_over_{t:g}m" for t in (0.25, 0.5, 1, 2, 4, 8))
    assert main([*argv, "--height-steps", "1"]) == 2  # the scene holds other steps
    assert "with [0.25, 0.5, 1.0, 2.0, 4.0, 8.0] height steps (m), not [1.0]" in (
        capsys.readouterr().err
    )


def test_the_scene_sets_the_learner_and_confidence_only_where_not_given():
    """Elevation only: `seed` trusting σ_p < 5; imagery (with or without elevation):
    `experts` and the service's confidence (None: Hyperparameters' default); given
    values stand."""

    def defaults(**given):
        args = Namespace(image=None, dem=None, dsm=None, dtm=None, learner=None)
        args.confidence_sigma = None
        vars(args).update(given)
        apply_scene_defaults(args)
        return args.learner, args.confidence_sigma

    assert defaults(dsm="s.tif", dtm="t.tif") == ("seed", 5.0)
    assert defaults(dem="d.tif") == ("seed", 5.0)
    assert defaults(image="i.tif", dem="d.tif") == ("experts", None)
    assert defaults(image="i.tif") == ("experts", None)
    assert defaults(dsm="s.tif", learner="pooled", confidence_sigma=1.0) == ("pooled", 1.0)
    assert defaults(image="i.tif", learner="seed", confidence_sigma=1.5) == ("seed", 1.5)


def test_learning_curve_on_lidar_with_a_hand_trained_baseline_from_other_tiles(
    tmp_path, capsys, shared_data
):
    """--train-elevation gives the hand-trained baseline scenes of elevation only (here
    another IGN LiDAR HD tile), ingested in the target's feature space."""
    village = lidar_tile(shared_data, "0299_6802")
    out = tmp_path / "out"
    argv = ["experiment", "learning-curve", "--data-dir", str(tmp_path / "data")]
    argv += ["--out", str(out), *lidar_scene(shared_data, "0292_6833"), "--name", "town"]
    argv += ["--train-elevation", *village, "--minutes", "0.3", "--every", "9"]
    assert main(argv) == 0
    report = json.loads((out / "town-learning-curve.json").read_text())
    assert report["hand_trained_scenes"] == [village[0]]
    # the village's LiDAR classes tell the town's apart far better than a constant map
    assert 0 < report["hand_trained_mae"] < report["constant_mae"] / 2
    scenes = MissionService.open(str(tmp_path / "data")).scenes
    assert set(scenes.names()) == {"town", "town-train-0"}
    assert "image" not in scenes.open("town-train-0").layers
    assert "hand-trained MLP (1 other scenes)" in capsys.readouterr().out
