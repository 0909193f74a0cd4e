"""`mollsvc mission create|info|ingest|predict`: the commands do what the service does, a
replayed log changes nothing, the GeoTIFF lands on the right grid, and bad input exits with
status 2 and one line on stderr."""

from __future__ import annotations

import csv
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from missions_helpers import (
    DECODE_RTOL,
    Grid,
    Samples,
    assert_stats_close,
    dubai_image,
    feature_raster,
    ingest_dubai,
    random_log,
    reference_examples,
    reference_from_ledger,
)
from pyproj import Transformer
from rasterio.windows import Window

from mollsvc.cli import main
from mollsvc.costs import LOG_COST_THRESHOLDS
from mollsvc.service.missions import MissionService

HYPER_ARGS = {
    "--alpha": 0.3,
    "--sigma-l": 0.6,
    "--sigma-g": 0.2,
    "--max-range": 10.0,
    "--range-bucket": 0.8,
    "--confidence-sigma": 0.9,
}
HYPER_DICT = {
    "alpha": 0.3,
    "sigma_l": 0.6,
    "sigma_g": 0.2,
    "max_range_m": 10.0,
    "range_bucket_m": 0.8,
    "confidence_sigma": 0.9,
}


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def error_line(err: str) -> str:
    """The one line on stderr, without progress-bar carriage-return redraws (as in
    test_cli_scene: the message comes after the bar is cleared and ends the output)."""
    assert err.endswith("\n") and err.count("\n") == 1, repr(err)
    return err.rstrip("\n").split("\r")[-1]


def error_message(err: str) -> str:
    """The one "mollsvc: error: …" message on stderr, wherever a progress bar left it."""
    assert err.count("mollsvc: error: ") == 1, repr(err)
    return "mollsvc: error: " + err.split("mollsvc: error: ", 1)[1].split("\n", 1)[0]


@pytest.fixture(scope="module")
def data(shared_data, tmp_path_factory):
    """(data dir, scene, grid, features) with the mission store at its default place."""
    data_dir = tmp_path_factory.mktemp("cli-mission-data")
    scene = ingest_dubai(
        data_dir, "cli-dubai", dubai_image(shared_data, 2, 9), (404000.0, 2791000.0)
    )
    return (
        data_dir,
        scene,
        Grid.of(scene),
        feature_raster(scene, scene.manifest["default_feature_set"]),
    )


def create(capsys, data_dir, scene="cli-dubai") -> str:
    flags = [str(v) for kv in HYPER_ARGS.items() for v in kv]
    code, out, err = run(
        capsys, "mission", "create", "--scene", scene, *flags, "--data-dir", data_dir
    )
    assert code == 0, err
    assert re.fullmatch(r"m[0-9a-f]{12}\n", out), out
    return out.strip()


def info(capsys, data_dir, mission_id) -> dict:
    code, out, err = run(capsys, "mission", "info", mission_id, "--json", "--data-dir", data_dir)
    assert code == 0, err
    return json.loads(out)


def write_csv(path: Path, log: Samples, batch_ids: list[str] | None = None) -> Path:
    columns = ["range_m", "cost", "x", "y"] + (["batch_id"] if batch_ids else [])
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(columns)
        for i in range(len(log)):
            row = [repr(float(v)) for v in (log.range_m[i], log.cost[i], log.x[i], log.y[i])]
            writer.writerow(row + ([batch_ids[i]] if batch_ids else []))
    return path


def ingest(capsys, data_dir, mission_id, csv_path, *extra) -> dict:
    code, out, err = run(
        capsys, "mission", "ingest", mission_id, csv_path, "--json", "--data-dir", data_dir, *extra
    )
    assert code == 0, err
    return json.loads(out)


def sample_log(grid: Grid, n: int, seed: int) -> Samples:
    log = random_log(grid, n, seed=seed, rows=(100, 140), cols=(100, 150))
    log.cost[:3] = [0.0, math.nan, -1.0]  # rejected as bad costs
    return log


def test_create_prints_an_id_and_info_reports_the_mission(capsys, data):
    data_dir, scene, _, _ = data
    mission_id = create(capsys, data_dir)
    summary = info(capsys, data_dir, mission_id)
    assert summary["id"] == mission_id and summary["scene"] == scene.name
    assert summary["feature_set"] == scene.manifest["default_feature_set"]
    assert summary["hyperparameters"] == {
        **HYPER_DICT,
        "features": None,
        "learner": "seed",
        "component_noise": True,
        "noise_prior_n": 20.0,
        "noise_prior_sigma_l": None,
        "correlation_m": 0.0,
        "prior_cost": None,
        "point_estimate": "mean",
    }
    assert summary["component_sigma_l"] is None  # the seed learner has the one sigma_l
    assert (summary["model_version"], summary["examples"], summary["batches"]) == (0, 0, 0)
    code, out, _ = run(capsys, "mission", "info", mission_id, "--data-dir", data_dir)
    assert code == 0 and mission_id in out and "model version 0" in out


def test_create_with_json_prints_the_id_as_json(capsys, data):
    data_dir, *_ = data
    code, out, _ = run(
        capsys, "mission", "create", "--scene", "cli-dubai", "--json", "--data-dir", data_dir
    )
    assert code == 0 and re.fullmatch(r"m[0-9a-f]{12}", json.loads(out)["id"])


def test_ingest_with_batch_ids_learns_the_log_and_a_replay_is_all_duplicates(
    capsys, data, tmp_path
):
    data_dir, _, grid, features = data
    mission_id = create(capsys, data_dir)
    log = sample_log(grid, 900, seed=71)
    ids = [f"tick-{i // 300}" for i in range(900)]
    path = write_csv(tmp_path / "drive.csv", log, ids)

    first = ingest(capsys, data_dir, mission_id, path)
    expected = reference_examples(grid, log, 10.0, 0.8)
    assert (first["batches"], first["duplicate_batches"], first["received"]) == (3, 0, 900)
    assert first["rejected_bad_cost"] == 3
    assert first["accepted"] + first["ignored_range"] + first["rejected_bad_cost"] == 900
    assert first["n_examples"] == len(expected) and first["new_cells"] == len(expected)
    service = MissionService.open(data_dir)
    assert service.missions.batch_ids(mission_id) == {"tick-0", "tick-1", "tick-2"}
    stats = service.missions.get(mission_id).stats
    assert_stats_close(stats, reference_from_ledger(features, expected), DECODE_RTOL)

    again = ingest(capsys, data_dir, mission_id, path)
    assert again["duplicate_batches"] == again["batches"] == 3
    assert (again["model_version"], again["n_examples"]) == (first["model_version"], len(expected))
    summary = info(capsys, data_dir, mission_id)
    assert (summary["batches"], summary["examples"]) == (3, len(expected))
    assert summary["model_version"] == first["model_version"]


def test_ingest_without_batch_ids_cuts_batches_and_replays_idempotently(capsys, data, tmp_path):
    data_dir, _, grid, features = data
    mission_id = create(capsys, data_dir)
    log = sample_log(grid, 1000, seed=72)
    path = write_csv(tmp_path / "samples.csv", log)
    first = ingest(capsys, data_dir, mission_id, path, "--batch-size", 128)
    assert (first["batches"], first["duplicate_batches"]) == (math.ceil(1000 / 128), 0)
    assert len(MissionService.open(data_dir).missions.batch_ids(mission_id)) == 8
    again = ingest(capsys, data_dir, mission_id, path, "--batch-size", 128)
    assert again["duplicate_batches"] == again["batches"] == 8
    expected = reference_examples(grid, log, 10.0, 0.8)
    stats = MissionService.open(data_dir).missions.get(mission_id).stats
    assert_stats_close(stats, reference_from_ledger(features, expected), DECODE_RTOL)


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    """A mission with a log ingested through the service (the subject here is `predict`)."""
    data_dir, scene, grid, _ = data
    service = MissionService.open(data_dir)
    from mollsvc.service.missions import Hyperparameters

    mission_id = service.create_mission(scene.name, Hyperparameters(**HYPER_DICT)).id
    service.ingest(mission_id, random_log(grid, 400, seed=73, rows=(50, 400)).batch("b"))
    return mission_id


def test_predict_writes_the_whole_scene_on_the_scene_grid(capsys, data, trained, tmp_path):
    data_dir, _, grid, _ = data
    out_path = tmp_path / "whole.tif"
    code, out, err = run(
        capsys, "mission", "predict", trained, "--out", out_path, "--data-dir", data_dir
    )
    assert code == 0, err
    assert out.strip() == str(out_path)
    pred = MissionService.open(data_dir).predict(trained, Window(0, 0, grid.width, grid.height))
    with rasterio.open(out_path) as ds:
        assert ds.count == 3 and ds.descriptions == ("cost", "sigma", "confidence")
        assert (ds.width, ds.height) == (grid.width, grid.height)
        assert ds.crs.to_epsg() == 32640
        assert ds.transform.almost_equals(Affine(grid.res, 0, grid.left, 0, -grid.res, grid.top))
        cost, sigma, confidence = ds.read()
    np.testing.assert_allclose(cost, pred.cost, rtol=1e-6)
    np.testing.assert_allclose(sigma, pred.sigma, rtol=1e-6)
    np.testing.assert_array_equal(confidence == 1, pred.confident)


def test_predict_with_bounds_writes_the_window_covering_them(capsys, data, trained, tmp_path):
    data_dir, _, grid, _ = data
    # not on pixel edges, and reaching 3 m beyond the scene's left edge
    left, bottom = grid.left - 3.2, grid.top - 80.3
    right, top = grid.left + 40.1, grid.top - 20.6
    out_path = tmp_path / "bounds.tif"
    code, _, err = run(
        capsys,
        "mission",
        "predict",
        trained,
        "--out",
        out_path,
        "--bounds",
        f"{left},{bottom},{right},{top}",
        "--data-dir",
        data_dir,
    )
    assert code == 0, err
    col0, col1 = (
        math.floor((left - grid.left) / grid.res),
        math.ceil((right - grid.left) / grid.res),
    )
    row0, row1 = math.floor((grid.top - top) / grid.res), math.ceil((grid.top - bottom) / grid.res)
    window = Window(col0, row0, col1 - col0, row1 - row0)
    pred = MissionService.open(data_dir).predict(trained, window)
    with rasterio.open(out_path) as ds:
        assert (ds.width, ds.height) == (col1 - col0, row1 - row0) == (88, 120)
        x0, y0 = grid.left + col0 * grid.res, grid.top - row0 * grid.res
        assert ds.transform.almost_equals(Affine(grid.res, 0, x0, 0, -grid.res, y0))
        cost = ds.read(1)
    assert np.isnan(cost[:, :7]).all() and np.isfinite(cost[:, 7:]).all()
    np.testing.assert_allclose(cost, pred.cost, rtol=1e-6)


def test_predict_with_bounds_in_another_crs_covers_them(capsys, data, trained, tmp_path):
    data_dir, _, grid, _ = data
    box = (grid.left + 20.0, grid.top - 60.0, grid.left + 50.0, grid.top - 30.0)
    to_lonlat = Transformer.from_crs("EPSG:32640", "EPSG:4326", always_xy=True)
    lon, lat = to_lonlat.transform([box[0], box[2]], [box[1], box[3]])
    out_path = tmp_path / "lonlat.tif"
    bounds = f"{lon[0]},{lat[0]},{lon[1]},{lat[1]}"
    code, _, err = run(
        capsys,
        "mission",
        "predict",
        trained,
        "--out",
        out_path,
        "--bounds",
        bounds,
        "--crs",
        "EPSG:4326",
        "--data-dir",
        data_dir,
    )
    assert code == 0, err
    with rasterio.open(out_path) as ds:
        b = ds.bounds
    assert b.left <= box[0] and b.bottom <= box[1] and b.right >= box[2] and b.top >= box[3]
    assert b.right - b.left < 32.0 and b.top - b.bottom < 32.0  # and not much more


# --- bad input ---------------------------------------------------------------------------


def test_ingest_errors_are_one_line_after_the_progress_bar_is_cleared(capsys, data, tmp_path):
    data_dir, _, grid, _ = data
    path = write_csv(tmp_path / "ok.csv", sample_log(grid, 20, seed=74))
    code, _, err = run(capsys, "mission", "ingest", "mdeadbeef0000", path, "--data-dir", data_dir)
    assert code == 2
    assert error_line(err) == "mollsvc: error: no mission 'mdeadbeef0000'"


def test_unknown_mission_exits_2_with_one_line(capsys, data, tmp_path):
    data_dir, _, grid, _ = data
    path = write_csv(tmp_path / "ok.csv", sample_log(grid, 20, seed=74))
    for argv in (
        ["info", "mdeadbeef0000"],
        ["ingest", "mdeadbeef0000", path],
        ["predict", "mdeadbeef0000", "--out", tmp_path / "x.tif"],
    ):
        code, out, err = run(capsys, "mission", *argv, "--data-dir", data_dir)
        assert code == 2 and out == ""
        assert error_message(err) == "mollsvc: error: no mission 'mdeadbeef0000'", argv
    assert not (tmp_path / "x.tif").exists()


def test_create_on_an_unknown_scene_exits_2(capsys, data):
    data_dir, *_ = data
    code, out, err = run(capsys, "mission", "create", "--scene", "nowhere", "--data-dir", data_dir)
    assert code == 2 and out == ""
    assert error_message(err).startswith("mollsvc: error: no scene 'nowhere'")


def test_create_with_an_invalid_hyperparameter_exits_2(capsys, data):
    data_dir, *_ = data
    code, _, err = run(
        capsys, "mission", "create", "--scene", "cli-dubai", "--alpha", "-1", "--data-dir", data_dir
    )
    assert code == 2 and "alpha" in error_message(err)


def write_text(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("x,y,cost\n1,2,3\n", "lacks column(s) range_m"),
        ("x,y,range_m\n1,2,3\n", "lacks column(s) cost"),
        ("", "lacks column(s) x, y, cost, range_m"),
        (
            "x,y,cost,range_m\n{x},{y},40,1\n{x},{y},forty,1\n",
            ":3: x, y, cost, range_m must be numbers",
        ),
        ("x,y,cost,range_m\n{x},{y},40,\n", ":2: x, y, cost, range_m must be numbers"),
    ],
    ids=["no range_m", "no cost", "empty file", "non-numeric cost", "empty range"],
)
def test_a_malformed_sample_log_exits_2_and_learns_nothing(
    capsys, data, tmp_path, content, message
):
    data_dir, _, grid, _ = data
    mission_id = create(capsys, data_dir)
    x, y = grid.centre(120, 120)
    path = write_text(tmp_path / "bad.csv", content.format(x=float(x), y=float(y)))
    code, out, err = run(capsys, "mission", "ingest", mission_id, path, "--data-dir", data_dir)
    assert code == 2 and out == ""
    line = error_message(err)
    assert line.startswith("mollsvc: error: ") and message in line, line
    summary = info(capsys, data_dir, mission_id)
    assert (summary["examples"], summary["batches"]) == (0, 0)


def test_a_missing_sample_log_exits_2(capsys, data, tmp_path):
    data_dir, *_ = data
    mission_id = create(capsys, data_dir)
    code, _, err = run(
        capsys, "mission", "ingest", mission_id, tmp_path / "nope.csv", "--data-dir", data_dir
    )
    assert code == 2 and "no such file" in error_message(err)


@pytest.mark.parametrize("bounds", ["1,2,3", "a,b,c,d"])
def test_predict_with_malformed_bounds_exits_2(capsys, data, trained, tmp_path, bounds):
    data_dir, *_ = data
    code, _, err = run(
        capsys,
        "mission",
        "predict",
        trained,
        "--out",
        tmp_path / "b.tif",
        "--bounds",
        bounds,
        "--data-dir",
        data_dir,
    )
    assert code == 2 and "--bounds takes left,bottom,right,top" in error_message(err)


def test_two_different_logs_with_the_same_file_name_are_both_learned(capsys, data, tmp_path):
    """Logs are often named alike (one `samples.csv` per day or per run). Replaying the same
    log must be idempotent, but a different log that happens to share the file name is new
    data and must not be discarded as a replay."""
    data_dir, _, grid, features = data
    mission_id = create(capsys, data_dir)
    day1 = random_log(grid, 300, seed=75, rows=(100, 120), cols=(100, 120))
    day2 = random_log(grid, 300, seed=76, rows=(300, 320), cols=(300, 320))
    (tmp_path / "day1").mkdir()
    (tmp_path / "day2").mkdir()
    ingest(capsys, data_dir, mission_id, write_csv(tmp_path / "day1" / "samples.csv", day1))
    second = ingest(
        capsys, data_dir, mission_id, write_csv(tmp_path / "day2" / "samples.csv", day2)
    )
    assert second["duplicate_batches"] == 0
    both = Samples(
        *(
            np.concatenate([getattr(day1, f), getattr(day2, f)])
            for f in ("x", "y", "cost", "range_m")
        )
    )
    expected = reference_examples(grid, both, 10.0, 0.8)
    stats = MissionService.open(data_dir).missions.get(mission_id).stats
    assert_stats_close(stats, reference_from_ledger(features, expected), DECODE_RTOL)


def test_an_experts_mission_reports_its_noise_per_mixture_component(capsys, data, tmp_path):
    """`mission create --learner experts` fits a σ_l per component; `info` shows them, the
    same as the service's own model of the mission; with --correlation-m 4 cells, its
    examples count as 1/16 of independent ones; --prior-cost and --point-estimate reach
    the mission."""
    data_dir, _, grid, _ = data
    code, out, err = run(
        capsys, "mission", "create", "--scene", "cli-dubai", "--learner", "experts",
        "--correlation-m", str(4 * grid.res), "--prior-cost", "48", "--data-dir", data_dir,
        "--point-estimate", "median",
    )  # fmt: skip
    assert code == 0, err
    mission_id = out.strip()
    ingest(capsys, data_dir, mission_id, write_csv(tmp_path / "s.csv", sample_log(grid, 800, 7)))
    summary = info(capsys, data_dir, mission_id)
    assert summary["hyperparameters"]["learner"] == "experts"
    assert summary["hyperparameters"]["prior_cost"] == 48.0
    service = MissionService.open(data_dir)
    model = service.model(service.mission(mission_id))
    assert model.serves_median
    np.testing.assert_array_equal(model.stats.thresholds, LOG_COST_THRESHOLDS)
    expected = model.group_sigma_l()
    np.testing.assert_allclose(summary["component_sigma_l"], expected)
    code, out, _ = run(capsys, "mission", "info", mission_id, "--data-dir", data_dir)
    assert code == 0 and "σ_l per mixture component" in out
    assert f"{expected[0]:.2f}" in out
    assert summary["independent_examples"] == pytest.approx(summary["examples"] / 16, abs=0.05)
    assert f"counted as    {summary['independent_examples']:g} independent examples" in out
