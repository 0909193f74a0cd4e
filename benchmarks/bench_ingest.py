"""Sample ingest through the service layer: samples/s and per-batch latency, SQLite and PostgreSQL.

Ours: `MissionService.ingest` of 2,000-sample batches on the bundled sample scene — one
transaction per batch: feature lookup through the paging cache, ledger read, merge, learn /
unlearn, ledger upsert, batch record, mission row update. SQLite is the default store in
the data dir (WAL, synchronous=FULL); PostgreSQL is MOLLSVC_TEST_POSTGRES_URL (default
postgresql://postgres@127.0.0.1:5432/test), in a schema of its own that is dropped afterwards;
skipped with the reason if it cannot connect.
Reference: the same batches pushed into a bare `SufficientStats.learn` of their features,
looked up beforehand (no ledger, no database): what learning alone costs (each batch the
best of REFERENCE_PASSES passes; ours is one pass, as a mission's ledger changes with each).

Batches: a vehicle drives the scene's roads at SPEED_M_S; at TICK_HZ each tick reports
SAMPLES_PER_BATCH cells (x, y = cell centres, scene CRS) drawn from the disc of RADIUS_M
around it; cost = the class cost of the cell in the bundled label mask × log-normal noise;
range_m = distance to the vehicle. The missions' max range is RADIUS_M, so every sample is
learned (new cell, averaged or replaced) or ignored as farther than its cell's best.

Run: .venv/bin/python benchmarks/bench_ingest.py
"""

from __future__ import annotations

import ast
import json
import os
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import psycopg
from psycopg import sql
from rasterio.crs import CRS

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import print_table

from mollsvc.costs import to_log_cost
from mollsvc.learning import SufficientStats
from mollsvc.sample import SampleScene, sample_scene
from mollsvc.service.features import feature_layer_name
from mollsvc.service.missions import Hyperparameters, MissionService, SampleBatch
from mollsvc.service.scenes import ingest
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import Scene, SceneStore

POSTGRES_URL = os.environ.get(
    "MOLLSVC_TEST_POSTGRES_URL", "postgresql://postgres@127.0.0.1:5432/test"
)
SAMPLES_PER_BATCH = 2_000
WARMUP, TIMED = 5, 150
REFERENCE_PASSES = 20
SPEED_M_S, TICK_HZ, RADIUS_M = 2.0, 5.0, 15.0
NOISE_SIGMA = 0.5  # σ of ln(cost) around the class cost, like the default σ_g
CLASS_COST = {
    "Road": 16,
    "Land (unpaved)": 32,
    "Unlabeled": 32,  # 0.2 % of the mask; perception still rates it
    "Vegetation": 10_000,
    "Building": 65_535,
    "Water": 65_535,
}
# The route in scene (col, row): east along the road past the buildings in the middle of the
# scene, then south along the main road.
ROUTE_COL_ROW = [(140, 555), (420, 540), (430, 1000)]


@dataclass
class Timing:
    """Per-batch wall times (s) of the timed batches, and the samples they carried."""

    seconds: np.ndarray
    samples: int

    @property
    def samples_per_s(self) -> float:
        return self.samples / float(self.seconds.sum())

    @property
    def batches_per_s(self) -> float:
        return len(self.seconds) / float(self.seconds.sum())

    def ms(self, q: float) -> float:
        return float(np.percentile(self.seconds, q)) * 1e3


def class_costs(sample: SampleScene) -> np.ndarray:
    """Cost (rows, cols) float64 of each pixel of the label mask (the scene grid)."""
    legend = json.loads(sample.legend.read_text())["mask_rgb_to_class"]
    rgb = cv2.cvtColor(cv2.imread(str(sample.labels), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    code = rgb.astype(np.int64) @ np.array([1 << 16, 1 << 8, 1])
    cost = np.full(code.shape, CLASS_COST["Unlabeled"], np.float64)  # also (0, 0, 0)
    for key, name in legend.items():
        r, g, b = ast.literal_eval(key)
        cost[code == (r << 16) + (g << 8) + b] = CLASS_COST[name]
    return cost


def vehicle_positions(scene: Scene, n: int) -> np.ndarray:
    """(n, 2) x, y (metres, scene CRS) of the vehicle at successive ticks along the route."""
    cols, rows = np.array(ROUTE_COL_ROW, np.float64).T
    x, y = scene.grid.rowcol_to_xy(rows, cols)
    legs = np.hypot(np.diff(x), np.diff(y))
    along = np.arange(n) * SPEED_M_S / TICK_HZ
    if along[-1] > legs.sum():
        raise ValueError(f"route is {legs.sum():.0f} m; {n} ticks need {along[-1]:.0f} m")
    start = np.r_[0.0, np.cumsum(legs)]
    return np.column_stack([np.interp(along, start, x), np.interp(along, start, y)])


def make_batches(scene: Scene, cost_map: np.ndarray, n: int, seed: int = 0) -> list[SampleBatch]:
    """One batch per tick: SAMPLES_PER_BATCH cells within RADIUS_M of the vehicle."""
    grid = scene.grid
    rng = np.random.default_rng(seed)
    reach = int(np.ceil(RADIUS_M / grid.resolution)) + 1
    d_row, d_col = np.mgrid[-reach : reach + 1, -reach : reach + 1].reshape(2, -1)
    batches = []
    for i, (vx, vy) in enumerate(vehicle_positions(scene, n)):
        row0, col0 = (int(v[0]) for v in grid.xy_to_rowcol(np.array([vx]), np.array([vy])))
        rows, cols = row0 + d_row, col0 + d_col
        x, y = grid.rowcol_to_xy(rows, cols)
        range_m = np.hypot(x - vx, y - vy)
        near = np.flatnonzero((range_m <= RADIUS_M) & grid.contains(rows, cols))
        pick = rng.choice(near, SAMPLES_PER_BATCH, replace=False)
        noise = rng.lognormal(0.0, NOISE_SIGMA, SAMPLES_PER_BATCH)
        cost = cost_map[rows[pick], cols[pick]] * noise
        batches.append(SampleBatch(f"tick-{i:05d}", x[pick], y[pick], cost, range_m[pick]))
    return batches


def bench_service(service: MissionService, scene: str, batches: list[SampleBatch]) -> Timing:
    """Ingest every batch into a new mission; time the batches after WARMUP."""
    mission = service.create_mission(scene, Hyperparameters(max_range_m=RADIUS_M))
    times = []
    for batch in batches:
        start = time.perf_counter()
        result = service.ingest(mission.id, batch)
        times.append(time.perf_counter() - start)
        if result.accepted != len(batch.x):
            raise RuntimeError(f"batch {batch.batch_id}: {result.to_dict()}")
    if service.missions.count_rows(mission.id) == 0:
        raise RuntimeError("nothing reached the ledger")
    return Timing(np.array(times[WARMUP:]), SAMPLES_PER_BATCH * (len(batches) - WARMUP))


def bench_reference(scene: Scene, featureset_id: str, batches: list[SampleBatch]) -> Timing:
    """`SufficientStats.learn` of each batch's features (looked up before timing); each
    batch's time is the best of REFERENCE_PASSES passes, as it is too short to time once."""
    grid = scene.grid
    reader = scene.reader(feature_layer_name(featureset_id))
    inputs = []
    for batch in batches:
        rows, cols = grid.xy_to_rowcol(batch.x, batch.y)
        X = np.ma.getdata(reader.gather(rows, cols)).astype(np.float64)
        inputs.append((X, to_log_cost(batch.cost)))
    times = np.full(len(inputs), np.inf)
    for _ in range(REFERENCE_PASSES):
        stats = SufficientStats.zeros(inputs[0][0].shape[1])
        for i, (X, y) in enumerate(inputs):
            start = time.perf_counter()
            stats.learn(X, y)
            times[i] = min(times[i], time.perf_counter() - start)
    return Timing(times[WARMUP:], SAMPLES_PER_BATCH * (len(batches) - WARMUP))


def connect_postgres() -> tuple[psycopg.Connection | None, str]:
    """An autocommit connection to POSTGRES_URL, or None and why not."""
    try:
        conn = psycopg.connect(POSTGRES_URL.replace("+psycopg", ""), connect_timeout=5)
    except psycopg.Error as exc:
        return None, f"{type(exc).__name__}: {str(exc).strip().splitlines()[0]}"
    conn.autocommit = True
    return conn, ""


@contextmanager
def private_schema(conn: psycopg.Connection) -> Iterator[str]:
    """POSTGRES_URL with a new schema as its search path, dropped afterwards: this run's
    tables match the code, whatever the shared database holds, and nothing is left behind."""
    name = f"bench_ingest_{uuid.uuid4().hex[:12]}"
    conn.execute(sql.SQL("CREATE SCHEMA {}").format(sql.Identifier(name)))
    try:
        separator = "&" if "?" in POSTGRES_URL else "?"
        yield f"{POSTGRES_URL}{separator}options=-csearch_path%3D{name}"
    finally:
        conn.execute(sql.SQL("DROP SCHEMA {} CASCADE").format(sql.Identifier(name)))


def rows_for(label: str, ours: Timing, ref: Timing) -> list[tuple[str, str, str, str]]:
    return [
        (
            f"{label}: samples/s",
            f"{ours.samples_per_s:,.0f}",
            f"{ref.samples_per_s:,.0f}",
            f"{ref.samples_per_s / ours.samples_per_s:,.0f}×",
        ),
        (
            f"{label}: batches/s",
            f"{ours.batches_per_s:.1f}",
            f"{ref.batches_per_s:,.0f}",
            f"{ref.batches_per_s / ours.batches_per_s:,.0f}×",
        ),
        (
            f"{label}: p50 ms per batch",
            f"{ours.ms(50):.1f}",
            f"{ref.ms(50):.3f}",
            f"{ours.ms(50) / ref.ms(50):,.0f}×",
        ),
        (
            f"{label}: p99 ms per batch",
            f"{ours.ms(99):.1f}",
            f"{ref.ms(99):.3f}",
            f"{ours.ms(99) / ref.ms(99):,.0f}×",
        ),
    ]


def main() -> None:
    sample = sample_scene()
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "data"
        ingest(
            SceneStore(data_dir),
            sample.name,
            [InputRaster("image", sample.image)],
            assigned=AssignedGeoref(
                CRS.from_user_input(sample.crs), sample.pixel_size_m, sample.origin
            ),
        )
        sqlite = MissionService.open(data_dir)
        scene = sqlite.scenes.open(sample.name)
        cost_map = class_costs(sample)
        if cost_map.shape != (scene.grid.height, scene.grid.width):
            raise ValueError(f"label mask {cost_map.shape} is not the scene grid")
        batches = make_batches(scene, cost_map, WARMUP + TIMED)
        ref = bench_reference(scene, scene.manifest["default_feature_set"], batches)
        rows = rows_for("SQLite", bench_service(sqlite, sample.name, batches), ref)
        admin, why_not = connect_postgres()
        if admin is None:
            print(f"PostgreSQL case skipped: cannot connect to {POSTGRES_URL} ({why_not})")
            rows.append(("PostgreSQL: skipped (cannot connect)", "", "", ""))
        else:
            with admin, private_schema(admin) as url:
                postgres = MissionService.open(data_dir, url)
                rows += rows_for("PostgreSQL", bench_service(postgres, sample.name, batches), ref)
                postgres.missions.engine.dispose()
    print_table(
        f"Sample ingest, {sample.name}: {TIMED} batches of {SAMPLES_PER_BATCH:,} samples "
        f"(after {WARMUP} warm-up), vehicle at {SPEED_M_S:g} m/s, {TICK_HZ:g} Hz, "
        f"{RADIUS_M:g} m radius; reference: bare SufficientStats.learn; "
        "ratio = ours' cost ÷ the reference's",
        rows,
    )


if __name__ == "__main__":
    main()
