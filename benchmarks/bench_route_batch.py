"""A batch of route legs through the real job queue: 1 vs 2 `mollsvc worker` processes.

The cost grid is bench_routes' real one (Dubai tile-1 class masks → costs, 0.35 m, 5714×2143
cells) written as a tiled GeoTIFF and uploaded as a cost raster; the batch is 10 legs
between seeded random cells at least 600 m apart. Each leg is one chunk task: with two
workers the legs run two at a time. Times are from submitting the job to its result, with
the workers already started and warm (numba kernels loaded).

Run: .venv/bin/python benchmarks/bench_route_batch.py [--quick]
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rasterio
from affine import Affine
from bench_routes import FULL_SHAPE, QUICK_SHAPE, dubai_mosaic
from common import print_table

from mollsvc.service.routes import store_cost_raster
from workers.queue import JobQueue
from workers.settings import WorkerSettings

RESOLUTION = 0.35
N_LEGS = 10


def write_cost_tif(path: Path, cost: np.ndarray) -> None:
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=cost.shape[1],
        height=cost.shape[0],
        count=1,
        dtype="float32",
        crs="EPSG:32640",
        transform=Affine(RESOLUTION, 0, 300000.0, 0, -RESOLUTION, 2800000.0),
        tiled=True,
        blockxsize=512,
        blockysize=512,
    ) as ds:
        ds.write(cost.astype(np.float32), 1)


def legs(cost: np.ndarray, n: int, min_m: float, seed: int = 0) -> list[list[list[float]]]:
    """n routes of 2 waypoints (scene x, y) on passable cells ≥ min_m apart."""
    rng = np.random.default_rng(seed)
    rows, cols = cost.shape
    out = []
    while len(out) < n:
        a, b = rng.integers(0, rows, 2), rng.integers(0, cols, 2)
        if np.hypot(a[0] - a[1], b[0] - b[1]) * RESOLUTION < min_m:
            continue
        if not (cost[a[0], b[0]] < 1000 and cost[a[1], b[1]] < 1000):
            continue
        xy = [
            [300000.0 + (c + 0.5) * RESOLUTION, 2800000.0 - (r + 0.5) * RESOLUTION]
            for r, c in zip(a, b, strict=True)
        ]
        out.append(xy)
    return out


def run_batch(settings: WorkerSettings, raster: str, routes: list, workers: int) -> float:
    env = dict(os.environ, MOLLSVC_DATA_DIR=str(settings.data_dir), MOLLSVC_CACHE_MB="256")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "api.cli", "worker"], env=env, stderr=subprocess.DEVNULL
        )
        for _ in range(workers)
    ]
    queue = JobQueue(settings)
    try:
        # warm every worker: short legs, more chunks than workers
        short = [[r[0], [r[0][0] + 20.0, r[0][1] - 20.0]] for r in routes[: 4 * workers]]
        warm = queue.submit("routes", {"waypoints": {"routes": short}, "cost_raster": raster})
        assert queue.wait(warm["id"], timeout=300)["state"] == "done"
        start = time.perf_counter()
        job = queue.submit("routes", {"waypoints": {"routes": routes}, "cost_raster": raster})
        done = queue.wait(job["id"], timeout=1800, poll=0.05)
        elapsed = time.perf_counter() - start
        assert done["state"] == "done", done
        assert done["result"]["properties"]["legs_without_path"] == 0
        return elapsed
    finally:
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            p.wait(60)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"a {QUICK_SHAPE} grid")
    args = parser.parse_args()
    shape = QUICK_SHAPE if args.quick else FULL_SHAPE
    cost = dubai_mosaic(shape)
    min_m = 0.3 * np.hypot(*shape) * RESOLUTION
    routes = legs(cost, N_LEGS, min_m)
    times = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory(prefix="bench-route-batch-") as tmp:
            settings = WorkerSettings(data_dir=Path(tmp), cache_mb=256)
            write_cost_tif(Path(tmp) / "cost.tif", cost)
            queue = JobQueue(settings)
            raster = store_cost_raster(queue.service, Path(tmp) / "cost.tif")["id"]
            times[workers] = run_batch(settings, raster, routes, workers)
    print_table(
        f"route batch: {N_LEGS} legs ≥ {min_m:.0f} m on a {shape[0]}×{shape[1]} real cost grid "
        "through the job queue",
        [
            (
                "2 workers vs 1, s",
                f"{times[2]:.2f}",
                f"{times[1]:.2f}",
                f"{times[1] / times[2]:.2f}× faster",
            ),
        ],
    )


if __name__ == "__main__":
    main()
