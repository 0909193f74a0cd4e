"""Helpers for API tests: an app on a temporary data dir with the bundled sample scene."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from api.app import create_app
from api.settings import Settings
from mollsvc.sample import sample_scene

# ground-truth costs of the sample mask's classes (../shared/data/README.md)
CLASS_COST = {
    "Building": 65535.0,
    "Land (unpaved)": 32.0,
    "Road": 16.0,
    "Vegetation": 10000.0,
    "Water": 65535.0,
    "Unlabeled": 48.0,
}


def truth_cost() -> np.ndarray:
    """(rows, cols) ground-truth cost of the sample scene from its RGB-coded mask."""
    import json

    sample = sample_scene()
    mask = cv2.cvtColor(cv2.imread(str(sample.labels)), cv2.COLOR_BGR2RGB)
    legend = json.loads(Path(sample.legend).read_text())["mask_rgb_to_class"]
    cost = np.full(mask.shape[:2], 48.0)
    for rgb, name in legend.items():
        colour = tuple(int(v) for v in rgb.strip("()").split(","))
        cost[(mask == colour).all(axis=-1)] = CLASS_COST[name]
    return cost


def tick_samples(
    cost: np.ndarray, row: int, col: int, rng: np.random.Generator, sensor_m: float = 15.0
) -> tuple[np.ndarray, tuple[float, float]]:
    """One perception tick at scene cell (row, col): rows [x, y, cost, range_m] within
    `sensor_m`, world coordinates of the sample scene, log-normal noise; and the vehicle xy."""
    sample = sample_scene()
    res = sample.pixel_size_m
    reach = int(sensor_m / res)
    rr, cc = np.mgrid[-reach : reach + 1, -reach : reach + 1]
    dist = np.hypot(rr, cc) * res
    r, c = row + rr[dist <= sensor_m], col + cc[dist <= sensor_m]
    ok = (r >= 0) & (r < cost.shape[0]) & (c >= 0) & (c < cost.shape[1])
    r, c, d = r[ok], c[ok], dist[dist <= sensor_m][ok]
    x = sample.origin[0] + (c + 0.5) * res
    y = sample.origin[1] - (r + 0.5) * res
    noisy = cost[r, c] * np.exp(rng.normal(0, 0.1 + 0.02 * d))
    vehicle = (sample.origin[0] + (col + 0.5) * res, sample.origin[1] - (row + 0.5) * res)
    return np.stack([x, y, noisy, d], axis=1), vehicle


def push_batches(
    client: object,
    mission: str,
    ticks: range,
    seed: int = 3,
    start: tuple[int, int] = (150, 200),
    step: tuple[int, int] = (40, 30),
) -> None:
    """POST one perception batch per tick along a line of the sample scene (cells from
    `start` by `step` per tick), each with its vehicle position; asserts 200."""
    cost, rng = truth_cost(), np.random.default_rng(seed)
    for t in ticks:
        row, col = start[0] + step[0] * t, start[1] + step[1] * t
        rows, vehicle = tick_samples(cost, row, col, rng)
        r = client.post(
            f"/missions/{mission}/samples",
            json={
                "batch_id": f"t{t}",
                "vehicle": {"x": vehicle[0], "y": vehicle[1]},
                "samples": rows.tolist(),
            },
        )
        assert r.status_code == 200, r.text


def make_app(data_dir: Path, **settings: object):
    return create_app(Settings(data_dir=data_dir, **settings))


def wait_done(client, job_id: str, timeout: float = 120.0) -> dict:
    """Poll GET /jobs/{id} until the job is final; asserts it is done; its record."""
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        record = client.get(f"/jobs/{job_id}").json()
        if record["state"] in ("done", "failed"):
            assert record["state"] == "done", record
            return record
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in {timeout:.0f} s")
