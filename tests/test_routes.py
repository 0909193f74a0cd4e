"""Route costing through the API and the CLI, checked against skimage's MCP_Geometric on the
same grids (a real cost map from the sample scene's labels, and a mission's prior)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import rasterio
from fastapi.testclient import TestClient
from geojson_pydantic import FeatureCollection
from rasterio.windows import Window
from skimage.graph import MCP_Geometric

from mollsvc.service.routes import CostSource, CostSpec
from tests.api_helpers import make_app, push_batches, truth_cost, wait_done
from tests.test_planning import mcp_cost_to_go

SCENE = "dubai-sample"


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    data_dir = tmp_path_factory.mktemp("routes")
    with TestClient(make_app(data_dir)) as client:
        yield client


@pytest.fixture(scope="module")
def grid(client):
    return client.app.state.service.scenes.open(SCENE).grid


@pytest.fixture(scope="module")
def cost_tif(grid, tmp_path_factory) -> Path:
    """The sample scene's ground-truth cost (from its class mask) as a GeoTIFF."""
    path = tmp_path_factory.mktemp("cost") / "cost.tif"
    cost = truth_cost().astype(np.float32)
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=grid.width,
        height=grid.height,
        count=1,
        dtype="float32",
        crs=grid.crs,
        transform=grid.transform,
    ) as ds:
        ds.write(cost, 1)
    return path


def mcp_cost(cost: np.ndarray, start, goal, connectivity: int, res: float) -> float:
    """MCP_Geometric's least cost from start to goal (16-connected: see test_planning)."""
    if connectivity == 8:
        mcp = MCP_Geometric(cost, fully_connected=True, sampling=(res, res))
        cumulative, _ = mcp.find_costs([start], [goal])
        return float(cumulative[goal])
    return float(mcp_cost_to_go(cost, start, 16, res)[goal])


def centre(grid, row: int, col: int) -> list[float]:
    x, y = grid.rowcol_to_xy(np.array([row]), np.array([col]))
    return [float(x[0]), float(y[0])]


ROUTE_CELLS = [(30, 40), (1000, 1080), (520, 90), (60, 1100)]


@pytest.mark.parametrize("connectivity", [8, 16])
def test_route_on_a_cost_raster_equals_mcp_geometric(client, grid, cost_tif, connectivity):
    with open(cost_tif, "rb") as f:
        raster = client.post("/cost-rasters", files={"cost": ("cost.tif", f, "image/tiff")})
    assert raster.status_code == 201, raster.text
    body = {
        "waypoints": {"coordinates": [centre(grid, *rc) for rc in ROUTE_CELLS]},
        "cost_raster": raster.json()["id"],
        "connectivity": connectivity,
        "margin_m": 20.0,
    }
    r = client.post("/routes", json=body)
    assert r.status_code == 202, r.text
    result = wait_done(client, r.json()["id"])["result"]
    FeatureCollection.model_validate(result)  # RFC 7946 structure
    cost = truth_cost()
    features = result["features"]
    assert len(features) == len(ROUTE_CELLS) - 1
    for i, feature in enumerate(features):
        want = mcp_cost(cost, ROUTE_CELLS[i], ROUTE_CELLS[i + 1], connectivity, grid.resolution)
        assert feature["properties"]["cost"] == pytest.approx(want, rel=1e-9)
        lon, lat = np.array(feature["geometry"]["coordinates"]).T
        assert np.all((lon >= -180) & (lon <= 180) & (lat >= -90) & (lat <= 90))
    for i, feature in enumerate(features):  # planned on crops holding both endpoints
        row0, col0, rows, cols = feature["properties"]["crop"]
        for r, c in ROUTE_CELLS[i : i + 2]:
            assert row0 <= r < row0 + rows and col0 <= c < col0 + cols
    total = result["properties"]
    assert total["cost"] == pytest.approx(sum(f["properties"]["cost"] for f in features))
    assert total["time_s"] > total["length_m"] / 5.0  # never faster than the road speed


def test_geojson_waypoints_in_lon_lat_and_the_cost_to_go_raster(client, grid, cost_tif, tmp_path):
    from tiles.grid import transform_xy

    xy = np.array([centre(grid, *rc) for rc in ROUTE_CELLS[:2]])
    lon, lat = transform_xy(xy[:, 0], xy[:, 1], grid.crs, "EPSG:4326")
    with open(cost_tif, "rb") as f:
        raster = client.post("/cost-rasters", files={"cost": ("cost.tif", f)}).json()["id"]
    line = {"type": "LineString", "coordinates": np.stack([lon, lat], 1).tolist()}
    body = {"waypoints": line, "cost_raster": raster, "cost_to_go": True}
    job = client.post("/routes", json=body).json()
    result = wait_done(client, job["id"])["result"]
    leg = result["features"][0]["properties"]
    want = mcp_cost(truth_cost(), ROUTE_CELLS[0], ROUTE_CELLS[1], 8, grid.resolution)
    assert leg["cost"] == pytest.approx(want, rel=1e-9)
    # the cost-to-go GeoTIFF, read back by GDAL, equals MCP_Geometric's on the same crop
    r = client.get(f"/jobs/{job['id']}/files/{leg['cost_to_go']}")
    assert r.status_code == 200
    (tmp_path / "ctg.tif").write_bytes(r.content)
    row0, col0, rows, cols = leg["crop"]
    with rasterio.open(tmp_path / "ctg.tif") as ds:
        assert ds.crs == grid.crs
        assert ds.transform == grid.window_transform(Window(col0, row0, cols, rows))
        got = ds.read(1)
    crop = truth_cost()[row0 : row0 + rows, col0 : col0 + cols]
    start = (ROUTE_CELLS[0][0] - row0, ROUTE_CELLS[0][1] - col0)
    reference = mcp_cost_to_go(crop, start, 8, grid.resolution)
    np.testing.assert_allclose(got, reference.astype(np.float32), rtol=1e-6)
    goal = (ROUTE_CELLS[1][0] - row0, ROUTE_CELLS[1][1] - col0)
    assert got[goal] == pytest.approx(want, rel=1e-6)
    assert client.get(f"/jobs/{job['id']}/files/other.tif").status_code == 404


def test_route_on_a_mission_prior_with_risk(client, grid):
    mission = client.post("/missions", json={"scene": SCENE}).json()["id"]
    push_batches(client, mission, range(6))
    body = {
        "waypoints": {"coordinates": [centre(grid, 100, 100), centre(grid, 900, 1000)]},
        "mission": mission,
        "risk": 1.0,
        "default_cost": 500.0,
    }
    result = wait_done(client, client.post("/routes", json=body).json()["id"])["result"]
    service = client.app.state.service
    source = CostSource(
        service, CostSpec(mission=mission, risk=1.0, default_cost=500.0, connectivity=8)
    )
    planning = source.read(Window(0, 0, grid.width, grid.height))
    p = service.predict(mission, Window(0, 0, grid.width, grid.height))
    expected = np.where(p.confident, np.exp(p.mu.astype(np.float64) + p.sigma), 500.0)
    np.testing.assert_allclose(planning, expected, rtol=1e-12)
    want = mcp_cost(planning, (100, 100), (900, 1000), 8, grid.resolution)
    assert result["features"][0]["properties"]["cost"] == pytest.approx(want, rel=1e-9)
    assert result["properties"]["model_version"] == service.mission(mission).version


@pytest.mark.parametrize(
    "body, match",
    [
        ({"waypoints": {"coordinates": [[0.0, 0.0], [1.0, 1.0]]}}, "outside the cost grid"),
        ({"waypoints": {"coordinates": [[318600.0, 2777400.0]]}}, "at least 2"),
        ({"waypoints": {"type": "Polygon", "coordinates": []}}, "LineString"),
    ],
)
def test_bad_waypoints_are_4xx(client, body, match):
    mission = client.post("/missions", json={"scene": SCENE}).json()["id"]
    r = client.post("/routes", json={**body, "mission": mission})
    assert r.status_code == 422 and match in r.json()["detail"], r.text


def test_bad_cost_raster_upload_is_4xx(client):
    r = client.post("/cost-rasters", files={"cost": ("x.tif", b"II*\x00garbage")})
    assert r.status_code == 422 and "GeoTIFF" in r.json()["detail"]
    r = client.post("/routes", json={"waypoints": {"coordinates": []}, "cost_raster": "nope"})
    assert r.status_code == 422


def test_cli_route(tmp_path, cost_tif, grid, capsys):
    from api.cli import main

    waypoints = tmp_path / "w.json"
    waypoints.write_text(json.dumps({"coordinates": [centre(grid, *rc) for rc in ROUTE_CELLS]}))
    out = tmp_path / "route.geojson"
    code = main(
        [
            "route",
            "--data-dir",
            str(tmp_path / "data"),
            "--cost-tif",
            str(cost_tif),
            "--waypoints",
            str(waypoints),
            "--out",
            str(out),
        ]
    )
    assert code == 0, capsys.readouterr().err
    result = json.loads(out.read_text())
    FeatureCollection.model_validate(result)
    want = sum(
        mcp_cost(truth_cost(), ROUTE_CELLS[i], ROUTE_CELLS[i + 1], 8, grid.resolution)
        for i in range(len(ROUTE_CELLS) - 1)
    )
    assert result["properties"]["cost"] == pytest.approx(want, rel=1e-9)
    assert "total: cost" in capsys.readouterr().out
