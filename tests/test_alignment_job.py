"""The misalignment search as a job through the API: a known misregistration of the real
sample imagery is recovered, the files read back, and applying it relearns the mission."""

from __future__ import annotations

import io

import numpy as np
import pytest
import rasterio
from fastapi.testclient import TestClient
from PIL import Image

from mollsvc.service.missions import shift_cells
from tests.api_helpers import make_app, truth_cost, wait_done

SCENE = "dubai-sample"
TRUE_OFFSET = (-3.85, 4.9)  # the imagery is 3.85 m west and 4.9 m north of the vehicle frame


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory):
    with TestClient(make_app(tmp_path_factory.mktemp("align"))) as client:
        yield client


def misregistered_batches(grid, offset, n_ticks: int = 40, sensor_m: float = 10.0):
    """Perception along a diagonal drive whose labels come from the class mask displaced by
    `offset` (east, north m): the vehicle at cell c sees what the imagery shows at c + shift."""
    cost = truth_cost()
    d_row, d_col = shift_cells(*offset, grid.resolution)
    reach = int(sensor_m / grid.resolution)
    rr, cc = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    dist = np.hypot(rr, cc) * grid.resolution
    rr, cc, dist = rr[dist <= sensor_m], cc[dist <= sensor_m], dist[dist <= sensor_m]
    rng = np.random.default_rng(5)
    for t in range(n_ticks):
        row, col = 60 + 23 * t, 80 + 24 * t
        r, c = row + rr, col + cc
        ok = (
            (r + d_row >= 0)
            & (r + d_row < cost.shape[0])
            & (c + d_col >= 0)
            & (c + d_col < cost.shape[1])
            & (r >= 0)
            & (c >= 0)
        )
        x, y = grid.rowcol_to_xy(r[ok], c[ok])
        seen = cost[r[ok] + d_row, c[ok] + d_col] * np.exp(rng.normal(0, 0.2, ok.sum()))
        yield f"align-{t}", np.stack([x, y, seen, dist[ok]], axis=1)


def drive(client, grid, offset, learner: str = "seed") -> str:
    body = {"scene": SCENE, "hyperparameters": {"learner": learner}}
    mission = client.post("/missions", json=body).json()["id"]
    for batch_id, rows in misregistered_batches(grid, offset):
        r = client.post(
            f"/missions/{mission}/samples", json={"batch_id": batch_id, "samples": rows.tolist()}
        )
        assert r.status_code == 200, r.text
    return mission


def search(client, mission: str, model: str = "auto") -> dict:
    r = client.post(f"/missions/{mission}/alignment", json={"extent_m": 6.3, "model": model})
    assert r.status_code == 202, r.text
    return wait_done(client, r.json()["id"])


def test_alignment_recovers_a_known_shift_and_apply_relearns(client, tmp_path):
    service = client.app.state.service
    grid = service.scenes.open(SCENE).grid
    # the hand-drawn mask is not exactly registered on its image: along this drive the
    # search finds that residual with no shift imposed; the imposed one comes on top of it
    control = search(client, drive(client, grid, (0.0, 0.0)))["result"]["best_offset_on_grid_m"]
    assert max(map(abs, control)) <= 1.0  # within two cells

    mission = drive(client, grid, TRUE_OFFSET)
    before = client.get(f"/missions/{mission}").json()
    record = search(client, mission)
    result = record["result"]
    assert result["model"] == "pooled"  # the default where the features have memberships
    east, north = np.subtract(result["best_offset_m"], control)
    assert abs(east - TRUE_OFFSET[0]) <= grid.resolution
    assert abs(north - TRUE_OFFSET[1]) <= grid.resolution
    assert result["gain_nats"] > 0 and result["n_examples"] > 1000
    assert result["peak_on_border"] is False
    surface = np.array(result["surface"])
    assert surface.shape == tuple(result["grid"]["shape"]) == (25, 25)  # ±6.3 m at 0.5 m
    # the zero shift is the examples as they stand: the linear model's evidence is this
    # (seed) mission's, the pooled model's that of a pooled mission of the same examples
    linear = search(client, mission, "linear")["result"]
    assert linear["model"] == "linear" and linear["n_dropped"] == result["n_dropped"]
    pooled = client.get(f"/missions/{drive(client, grid, TRUE_OFFSET, 'pooled')}").json()
    assert result["n_dropped"] == 0  # (the drive keeps 6.3 m from the scene's edge)
    assert np.array(linear["surface"])[12, 12] == pytest.approx(before["log_evidence"], rel=1e-6)
    assert surface[12, 12] == pytest.approx(pooled["log_evidence"], rel=1e-6)
    assert abs(np.subtract(linear["best_offset_m"], control)[0] - TRUE_OFFSET[0]) <= 1.0

    png = client.get(f"/jobs/{record['id']}/files/evidence.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert Image.open(io.BytesIO(png.content)).size[0] > 300
    tif = client.get(f"/jobs/{record['id']}/files/evidence.tif")
    (tmp_path / "evidence.tif").write_bytes(tif.content)
    with rasterio.open(tmp_path / "evidence.tif") as ds:
        np.testing.assert_allclose(ds.read(1), surface, rtol=1e-6)
        # pixel centres are the shifts: the top-left one is (-extent, +extent)
        x, y = ds.xy(0, 0)
        assert (x, y) == pytest.approx((-6.0, 6.0))

    r = client.post(f"/missions/{mission}/alignment/apply", json={"job": record["id"]})
    assert r.status_code == 200, r.text
    after = r.json()
    assert after["offset_m"] == pytest.approx(result["best_offset_m"])
    assert after["model_version"] == before["model_version"] + 1
    assert after["log_evidence"] > before["log_evidence"]
    assert after["examples"] <= before["examples"]


def test_alignment_of_an_empty_mission_is_refused(client):
    mission = client.post("/missions", json={"scene": SCENE}).json()["id"]
    r = client.post(f"/missions/{mission}/alignment", json={})
    assert r.status_code == 422 and "no examples" in r.json()["detail"]
    r = client.post(f"/missions/{mission}/alignment", json={"extent_m": 1e9})
    assert r.status_code == 422
    r = client.post(f"/missions/{mission}/alignment", json={"model": "experts"})
    assert r.status_code == 422 and "model" in r.text
    r = client.post(f"/missions/{mission}/alignment/apply", json={})
    assert r.status_code == 422 and "offset_x" in r.json()["detail"]
