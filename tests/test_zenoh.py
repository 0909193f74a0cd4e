"""The zenoh bridge over loopback: batches pushed and patches queried equal HTTP."""

from __future__ import annotations

import io
import json
import socket
import threading
import time

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient

from api.zenoh_bridge import PREFIX, zenoh_config
from tests.api_helpers import make_app, tick_samples, truth_cost


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def bridge(tmp_path_factory: pytest.TempPathFactory):
    port = _free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    app = make_app(tmp_path_factory.mktemp("zenoh"), zenoh=True, zenoh_listen=[endpoint])
    with TestClient(app) as client:
        session = zenoh.open(zenoh_config([], [endpoint]))
        time.sleep(1.0)  # let the peers connect
        yield client, session
        session.close()


def test_batches_over_zenoh_count_like_http_and_patches_are_the_same_bytes(bridge) -> None:
    client, session = bridge
    via_zenoh = client.post("/missions", json={"scene": "dubai-sample"}).json()["id"]
    via_http = client.post("/missions", json={"scene": "dubai-sample"}).json()["id"]
    counts: list[dict] = []
    got = threading.Event()

    def on_counts(sample: zenoh.Sample) -> None:
        counts.append(json.loads(sample.payload.to_bytes()))
        got.set()

    sub = session.declare_subscriber(f"{PREFIX}/{via_zenoh}/counts", on_counts)
    cost, rng = truth_cost(), np.random.default_rng(4)
    http_results = []
    for t in range(4):
        rows, _ = tick_samples(cost, 200 + 60 * t, 300 + 50 * t, rng)
        body = {"batch_id": f"z{t}", "samples": rows.tolist()}
        got.clear()
        session.put(f"{PREFIX}/{via_zenoh}/samples", json.dumps(body))
        assert got.wait(20), "no counts published"
        http_results.append(client.post(f"/missions/{via_http}/samples", json=body).json())
    # a retried batch over zenoh is a duplicate
    got.clear()
    session.put(f"{PREFIX}/{via_zenoh}/samples", json.dumps(body))
    assert got.wait(20)
    sub.undeclare()
    assert counts[-1]["duplicate"] is True
    for z, h in zip(counts[:4], http_results, strict=True):
        for key in ("received", "accepted", "ignored_range", "new_cells", "replaced", "averaged"):
            assert z[key] == h[key]
    for step in (1, 4):  # the full patch, and a coarse one of 4 × 4 cells a pixel
        params = f"x=318650;y=2777350;radius=20;format=npy;step={step}"
        replies = list(session.get(f"{PREFIX}/{via_zenoh}/prior?{params}", timeout=20))
        assert replies and replies[0].ok is not None
        zbytes = replies[0].ok.payload.to_bytes()
        http = client.get(
            f"/missions/{via_http}/prior",
            params={"x": 318650, "y": 2777350, "radius": 20, "format": "npy", "step": step},
        )
        assert zbytes == http.content
        assert np.load(io.BytesIO(zbytes)).shape[1] == 80 // step  # 40 m at 0.5 m cells


def test_bad_query_replies_with_an_error(bridge) -> None:
    client, session = bridge
    mission = client.post("/missions", json={"scene": "dubai-sample"}).json()["id"]
    replies = list(session.get(f"{PREFIX}/{mission}/prior?x=1;y=2;radius=99999", timeout=20))
    assert replies and replies[0].err is not None
    assert "radius" in json.loads(replies[0].err.payload.to_bytes())["detail"]
