"""The HTTP surface of missions: samples in (JSON and .npy), the prior patch out, errors."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import rasterio
from fastapi.testclient import TestClient
from rasterio.io import MemoryFile
from rasterio.windows import Window

from mollsvc.costmaps import to_scale
from tests.api_helpers import make_app, push_batches, tick_samples, truth_cost


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> TestClient:
    app = make_app(tmp_path_factory.mktemp("api"), max_body_bytes=2_000_000)
    with TestClient(app) as c:
        yield c


@pytest.fixture(scope="module")
def mission(client: TestClient) -> str:
    r = client.post(
        "/missions",
        json={
            "scene": "dubai-sample",
            "hyperparameters": {"alpha": 0.3, "sigma_l": 0.6, "sigma_g": 0.4, "max_range_m": 11},
        },
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture(scope="module")
def trained(client: TestClient, mission: str) -> str:
    push_batches(client, mission, range(12))
    return mission


def test_json_batch_reports_ledger_counts_and_a_new_model_version(client, trained) -> None:
    cost, rng = truth_cost(), np.random.default_rng(9)
    rows, _ = tick_samples(cost, 700, 700, rng)
    before = client.get(f"/missions/{trained}").json()["model_version"]
    r = client.post(
        f"/missions/{trained}/samples", json={"batch_id": "fresh", "samples": rows.tolist()}
    )
    body = r.json()
    assert r.status_code == 200
    assert body["received"] == len(rows)
    assert body["accepted"] + body["ignored_range"] + sum(body["rejected"].values()) == len(rows)
    assert body["ignored_range"] == int((rows[:, 3] > 11).sum())
    assert body["model_version"] == before + 1
    again = client.post(
        f"/missions/{trained}/samples", json={"batch_id": "fresh", "samples": rows.tolist()}
    ).json()
    assert again["duplicate"] is True
    assert again["model_version"] == body["model_version"]
    assert client.get(f"/missions/{trained}").json()["model_version"] == body["model_version"]


def test_npy_batch_equals_json_batch(client, mission) -> None:
    cost, rng = truth_cost(), np.random.default_rng(5)
    rows, _ = tick_samples(cost, 300, 900, rng)
    buf = io.BytesIO()
    np.save(buf, rows.astype(np.float64))
    r = client.post(
        f"/missions/{mission}/samples?batch_id=npy1",
        content=buf.getvalue(),
        headers={"Content-Type": "application/x-npy"},
    )
    assert r.status_code == 200, r.text
    assert r.json()["received"] == len(rows)
    assert r.json()["accepted"] > 0


@pytest.mark.parametrize(
    ("body", "fragment"),
    [
        ({"batch_id": "b", "samples": [[1, 2, 3]]}, "samples"),
        ({"samples": [[1, 2, 3, 4]]}, "batch_id"),
        ({"batch_id": "", "samples": []}, "batch_id"),
        ("not json", "invalid samples body"),
    ],
)
def test_malformed_batches_get_422_saying_what_was_wrong(client, mission, body, fragment) -> None:
    kwargs = {"content": body} if isinstance(body, str) else {"json": body}
    r = client.post(f"/missions/{mission}/samples", **kwargs)
    assert r.status_code == 422
    assert fragment in r.json()["detail"]


@pytest.mark.parametrize(
    "hyper", [{"sigma_g": 1.8e247}, {"sigma_l": -0.1}, {"sigma_l": 0, "sigma_g": 0}]
)
def test_out_of_range_noise_hyperparameters_get_422_naming_the_accepted_range(
    client, hyper
) -> None:
    r = client.post("/missions", json={"scene": "dubai-sample", "hyperparameters": hyper})
    assert r.status_code == 422, r.text
    assert "sigma_l and sigma_g" in r.json()["detail"]


def test_nan_coordinates_are_rejected_and_counted_not_learned(client, mission) -> None:
    before = client.get(f"/missions/{mission}").json()
    body = json.dumps({"batch_id": "nan", "samples": [[float("nan"), 1.0, 30.0, 2.0]] * 3})
    r = client.post(
        f"/missions/{mission}/samples", content=body, headers={"Content-Type": "application/json"}
    )
    assert r.status_code == 200
    assert r.json()["rejected"]["non_finite"] == 3
    assert client.get(f"/missions/{mission}").json()["examples"] == before["examples"]


def test_oversized_body_is_refused_with_413(client, mission) -> None:
    r = client.post(
        f"/missions/{mission}/samples",
        content=b"x" * 2_500_000,
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code == 413


def test_unknown_content_type_is_415(client, mission) -> None:
    r = client.post(
        f"/missions/{mission}/samples", content=b"abc", headers={"Content-Type": "text/csv"}
    )
    assert r.status_code == 415


def test_unknown_mission_is_404(client) -> None:
    r = client.post("/missions/nope/samples", json={"batch_id": "a", "samples": []})
    assert r.status_code == 404
    assert "nope" in r.json()["detail"]


def _patch(client, mission, fmt, **params):
    sample_x, sample_y = 318500 + 300.5 * 0.5, 2777500 - 300.5 * 0.5
    q = {"x": sample_x, "y": sample_y, "radius": 20, "format": fmt, **params}
    return client.get(f"/missions/{mission}/prior", params=q)


def test_npy_patch_equals_the_service_prediction(client, trained) -> None:
    r = _patch(client, trained, "npy")
    assert r.status_code == 200
    patch = np.load(io.BytesIO(r.content))
    assert patch.dtype == np.float16 and patch.shape[0] == 3
    gt = [float(v) for v in r.headers["X-Transform"].split(",")]
    service = client.app.state.service
    grid = service.scenes.open("dubai-sample").grid
    col = round((gt[0] - grid.transform.c) / grid.resolution)
    row = round((grid.transform.f - gt[3]) / grid.resolution)
    pred = service.predict(trained, Window(col, row, patch.shape[2], patch.shape[1]))
    np.testing.assert_allclose(patch[0].astype(np.float32), pred.cost, rtol=2e-3)
    np.testing.assert_allclose(patch[1].astype(np.float32), pred.sigma, rtol=2e-3)
    np.testing.assert_array_equal(patch[2] == 1, pred.confident)
    assert int(r.headers["X-Model-Version"]) == pred.model_version


def test_tif_patch_is_georeferenced_and_equals_npy(client, trained) -> None:
    npy = np.load(io.BytesIO(_patch(client, trained, "npy").content)).astype(np.float32)
    r = _patch(client, trained, "tif")
    with MemoryFile(r.content) as mem, mem.open() as ds:
        assert ds.crs.to_epsg() == 32640
        assert ds.count == 3 and ds.descriptions == ("cost", "sigma", "confidence")
        assert ds.transform.to_gdal() == tuple(
            float(v) for v in r.headers["X-Transform"].split(",")
        )
        np.testing.assert_allclose(ds.read(1), npy[0], rtol=2e-3)


def test_json_patch_only_for_small_radii(client, trained) -> None:
    small = _patch(client, trained, "json", radius=5)
    assert small.status_code == 200
    assert len(small.json()["cost"]) == small.json()["shape"][0]
    assert _patch(client, trained, "json", radius=100).status_code == 422


def test_radius_beyond_the_maximum_is_422(client, trained) -> None:
    r = _patch(client, trained, "npy", radius=10_000)
    assert r.status_code == 422
    assert "radius" in r.json()["detail"]


def test_a_coarse_patch_is_the_full_patch_at_its_blocks_centre_cells(client, trained) -> None:
    full = _patch(client, trained, "npy")
    coarse = _patch(client, trained, "npy", step=4)
    assert coarse.status_code == 200, coarse.text
    a, b = (np.load(io.BytesIO(r.content)).astype(np.float32) for r in (full, coarse))
    grid = client.app.state.service.scenes.open("dubai-sample").grid
    origin = []
    for r in (full, coarse):
        gt = [float(v) for v in r.headers["X-Transform"].split(",")]
        origin.append(
            (round((grid.transform.f - gt[3]) / 0.5), round((gt[0] - grid.transform.c) / 0.5))
        )
        assert gt[1] == (0.5 if r is full else 2.0) and gt[5] == -gt[1]
    (fr, fc), (cr, cc) = origin
    assert cr % 4 == 0 and cc % 4 == 0  # on the scene's lattice of 4 × 4 blocks
    assert cr <= fr < cr + 4 and cc <= fc < cc + 4  # covering the full patch
    assert (cr + 4 * b.shape[1] >= fr + a.shape[1]) and (cc + 4 * b.shape[2] >= fc + a.shape[2])
    # each coarse pixel is the full patch's value at its block's cell (2, 2)
    rows, cols = cr + 2 + 4 * np.arange(b.shape[1]) - fr, cc + 2 + 4 * np.arange(b.shape[2]) - fc
    ri, ci = np.flatnonzero((rows >= 0) & (rows < a.shape[1])), np.flatnonzero(cols < a.shape[2])
    ci = ci[cols[ci] >= 0]
    assert len(ri) >= 19 and len(ci) >= 19
    np.testing.assert_array_equal(b[:, ri][:, :, ci], a[:, rows[ri]][:, :, cols[ci]])
    with MemoryFile(_patch(client, trained, "tif", step=4).content) as mem, mem.open() as ds:
        assert ds.shape == b.shape[1:]
        assert ds.transform.to_gdal() == tuple(
            float(v) for v in coarse.headers["X-Transform"].split(",")
        )
        np.testing.assert_allclose(ds.read(1), b[0], rtol=2e-3)


def test_a_coarse_patch_may_reach_as_far_as_it_holds_no_more_cells(client, trained) -> None:
    assert _patch(client, trained, "npy", radius=600).status_code == 422
    r = _patch(client, trained, "npy", radius=600, step=4)  # ≤ 4 × 250 m
    assert r.status_code == 200, r.text
    rows, cols = np.load(io.BytesIO(r.content)).shape[1:]
    assert rows == cols and 600 <= rows <= 601  # 1200 m / (4 × 0.5 m), snapped outward
    too_far = _patch(client, trained, "npy", radius=1200, step=4)
    assert too_far.status_code == 422 and "1000" in too_far.json()["detail"]
    assert _patch(client, trained, "npy", step=0).status_code == 422


def test_a_patch_step_is_a_whole_number_of_cells(client, trained) -> None:
    from mollsvc.errors import InvalidParameters
    from mollsvc.service.patches import prior_patch

    service, x, y = client.app.state.service, 318650.0, 2777350.0
    a, grid_a = prior_patch(service, trained, x, y, 20.0, step=np.int64(4))
    b, grid_b = prior_patch(service, trained, x, y, 20.0, step=4)
    np.testing.assert_array_equal(a.cost, b.cost)
    assert grid_a == grid_b and grid_a.resolution == 2.0
    for bad in (2.5, 0, True):
        with pytest.raises(InvalidParameters, match="whole number"):
            prior_patch(service, trained, x, y, 20.0, step=bad)


def test_nav2_scale_is_the_documented_log_compression(client, trained) -> None:
    cost = np.load(io.BytesIO(_patch(client, trained, "npy").content)).astype(np.float32)
    levels = np.load(io.BytesIO(_patch(client, trained, "npy", scale="nav2").content))
    known = cost[2] == 1
    assert levels.dtype == np.uint8
    np.testing.assert_array_equal(levels[~known], 255)
    expected = to_scale(cost[0].astype(np.float64), known, "nav2")
    # float16 transport rounds costs: allow one level
    assert np.abs(levels[known].astype(int) - expected[known].astype(int)).max() <= 1
    assert set(np.unique(levels[known])) <= set(range(253)) | {254}


def test_patch_in_lon_lat_equals_patch_in_scene_crs(client, trained) -> None:
    from tiles.grid import transform_xy

    x, y = 318500 + 300.5 * 0.5, 2777500 - 300.5 * 0.5
    lon, lat = transform_xy(np.array([x]), np.array([y]), "EPSG:32640", "EPSG:4326")
    a = client.get(f"/missions/{trained}/prior", params={"x": x, "y": y, "radius": 20})
    b = client.get(
        f"/missions/{trained}/prior",
        params={"x": lon[0], "y": lat[0], "radius": 20, "crs": "EPSG:4326"},
    )
    assert a.content == b.content


def test_costmap_covers_the_scene(client, trained) -> None:
    r = client.get(f"/missions/{trained}/costmap.tif")
    assert r.status_code == 200
    with MemoryFile(r.content) as mem, mem.open() as ds:
        assert (ds.width, ds.height) == (1126, 1058)
        assert ds.descriptions == ("cost", "sigma", "confidence")


def test_track_and_examples_are_rfc7946_geojson(client, trained) -> None:
    track = client.get(f"/missions/{trained}/track.geojson").json()
    assert track["geometry"]["type"] == "LineString"
    lon, lat = track["geometry"]["coordinates"][0]
    assert 54 < lon < 56 and 24 < lat < 26  # Dubai, lon/lat order
    examples = client.get(f"/missions/{trained}/examples.geojson?limit=50").json()
    assert len(examples["features"]) == 50
    assert examples["properties"]["total"] > 50


def test_scene_upload_runs_ingest_as_a_job(client, shared_data) -> None:
    path = shared_data / "dubai" / "tile_2" / "images" / "image_part_004.jpg"
    with open(path, "rb") as fh:
        r = client.post(
            "/scenes",
            data={
                "name": "up1",
                "crs": "EPSG:32640",
                "pixel_size": 0.5,
                "origin_x": 300000,
                "origin_y": 2800000,
            },
            files={"image": ("a.jpg", fh, "image/jpeg")},
        )
    assert r.status_code == 202, r.text
    job = r.json()["id"]
    import time

    for _ in range(200):
        state = client.get(f"/jobs/{job}").json()
        if state["state"] in ("done", "failed"):
            break
        time.sleep(0.1)
    assert state["state"] == "done", state
    assert client.get("/scenes/up1").json()["georeference"]["status"] == "assigned, not surveyed"


@pytest.mark.parametrize("payload", [b"", b"II*\x00" + b"\x00" * 20, b"not a raster at all"])
def test_invalid_uploads_are_4xx_and_store_nothing(client, payload) -> None:
    r = client.post(
        "/scenes",
        data={"name": "bad1", "crs": "EPSG:32640", "pixel_size": 0.5, "origin_x": 0, "origin_y": 0},
        files={"image": ("x.tif", payload, "image/tiff")},
    )
    assert 400 <= r.status_code < 500
    assert "bad1" not in client.get("/scenes").json()
    uploads = client.app.state.service.scenes.data_dir / "uploads"
    assert not any(uploads.iterdir()) if uploads.exists() else True


def test_health_and_metrics(client, trained) -> None:
    assert client.get("/healthz").json()["status"] == "ok"
    text = client.get("/metrics").text
    assert "mollsvc_request_seconds_bucket" in text
    assert f'mollsvc_model_version{{mission="{trained}"}}' in text
    assert 'mollsvc_cache_events_total{cache="blocks",outcome="hit"}' in text


def test_raster_written_by_costmap_reads_in_rasterio(tmp_path, client, trained) -> None:
    path = tmp_path / "c.tif"
    path.write_bytes(client.get(f"/missions/{trained}/costmap.tif").content)
    with rasterio.open(path) as ds:
        assert ds.crs.to_epsg() == 32640


@pytest.mark.parametrize("ref", ["/etc/passwd", "../featuresets/x.json", "fs-../../etc"])
def test_feature_set_is_taken_by_id_never_by_path(client, ref) -> None:
    r = client.post("/missions", json={"scene": "dubai-sample", "feature_set": ref})
    assert 400 <= r.status_code < 500
    assert "root:" not in r.text


def test_a_patch_over_the_scene_edge_predicts_its_scene_cells_only(client, trained) -> None:
    """Hanging over the scene's upper-left corner, a patch (full-resolution and coarse) is
    the prediction of the same cells in a window on the scene, and NaN off it."""
    from mollsvc.service.patches import prior_patch

    service = client.app.state.service
    grid = service.scenes.open("dubai-sample").grid
    x, y = grid.transform.c + 20.0, grid.transform.f - 30.0  # 40 × 60 cells from the corner
    for step in (1, 4):
        over, patch_grid = prior_patch(service, trained, x, y, 60.0, step=step)
        row0, col0 = int(over.window.row_off), int(over.window.col_off)
        assert row0 < 0 and col0 < 0
        ri, ci = np.arange(over.cost.shape[0]), np.arange(over.cost.shape[1])
        on_rows, on_cols = ri[row0 + step * ri >= 0], ci[col0 + step * ci >= 0]
        first_row, first_col = row0 + step * on_rows[0], col0 + step * on_cols[0]
        inside = Window(first_col, first_row, step * len(on_cols), step * len(on_rows))
        on = service.predict(trained, inside, step=step)
        part = np.ix_(on_rows, on_cols)
        np.testing.assert_array_equal(over.cost[part], on.cost)
        np.testing.assert_array_equal(over.sigma[part], on.sigma)
        np.testing.assert_array_equal(over.confident[part], on.confident)
        off = np.ones(over.cost.shape, bool)
        off[part] = False
        assert np.isnan(over.cost[off]).all() and not over.confident[off].any()
        assert patch_grid.transform.a == step * grid.resolution
