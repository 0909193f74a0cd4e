"""Independent references for the mission tests: scene features read straight from the
feature COG with rasterio, the ledger rule written out cell by cell, dense posteriors, and
sample batches placed on known cells.

Nothing here calls the code under test except to build inputs (scene ingest, SampleBatch).
"""

from __future__ import annotations

import math
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from rasterio.crs import CRS
from rasterio.windows import Window
from sqlalchemy import create_engine, text

from mollsvc.features import FeatureParams
from mollsvc.service.missions import Hyperparameters, SampleBatch
from mollsvc.service.scenes import ingest
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import Scene, SceneStore

POSTGRES_ENV = "MOLLSVC_TEST_POSTGRES_URL"
UTM40N = CRS.from_epsg(32640)
PIXEL_M = 0.5
FEATURE_STORED_NODATA = -128

# Small, fast and deliberately not the defaults: the subject is the ledger, not the features.
FAST_FEATURES = FeatureParams(
    gabor_wavelength_m=3.0, window_m=4.0, mixture_components=3, mixture_samples=3000, seed=7
)

# Deliberately non-default mission hyperparameters (per-feature alpha is set where k is known).
HYPER = Hyperparameters(
    alpha=0.37,
    sigma_l=0.41,
    sigma_g=0.23,
    max_range_m=9.0,
    range_bucket_m=0.75,
    confidence_sigma=0.8,
)

# The relative error of the service's float32 feature decode (stored · float32(1/127)) against
# the exact value stored / 127: below 1e-7 per feature, far below the int8 step of 1/127.
DECODE_RTOL = 2e-6


def dubai_image(shared_data: Path, tile: int, part: int) -> Path:
    return shared_data / "dubai" / f"tile_{tile}" / "images" / f"image_part_{part:03d}.jpg"


def ingest_dubai(
    data_dir: Path,
    name: str,
    image: Path,
    origin: tuple[float, float],
    *,
    params: FeatureParams = FAST_FEATURES,
    featureset=None,
) -> Scene:
    """A non-georeferenced Dubai JPEG on an assigned 0.5 m UTM 40N grid with features."""
    return ingest(
        SceneStore(data_dir),
        name,
        [InputRaster("image", image)],
        assigned=AssignedGeoref(UTM40N, PIXEL_M, origin),
        params=None if featureset is not None else params,
        featureset=featureset,
    )


# --- features read independently -------------------------------------------------------


def feature_raster(scene: Scene, featureset_id: str) -> np.ndarray:
    """The scene's stored features as (rows, cols, k) float64 = stored / 127, NaN = no data,
    read with rasterio from the COG the manifest names (not through the paging cache)."""
    path = scene.folder / scene.manifest["layers"][f"features-{featureset_id}"]["file"]
    with rasterio.open(path) as ds:
        assert ds.nodata == FEATURE_STORED_NODATA
        stored = ds.read()
    values = stored.astype(np.float64) / 127.0
    values[stored == FEATURE_STORED_NODATA] = np.nan
    return np.moveaxis(values, 0, -1)


def window_features(features: np.ndarray, window: Window) -> np.ndarray:
    """(rows, cols, k) features of a window that may extend outside the scene (NaN there)."""
    height, width, k = features.shape
    out = np.full((int(window.height), int(window.width), k), np.nan)
    r0, c0 = int(window.row_off), int(window.col_off)
    rs, re = max(r0, 0), min(r0 + int(window.height), height)
    cs, ce = max(c0, 0), min(c0 + int(window.width), width)
    if rs < re and cs < ce:
        out[rs - r0 : re - r0, cs - c0 : ce - c0] = features[rs:re, cs:ce]
    return out


# --- geometry by hand -------------------------------------------------------------------


@dataclass(frozen=True)
class Grid:
    """The scene grid from its manifest numbers: upper-left (left, top), pixel size, shape."""

    left: float
    top: float
    res: float
    width: int
    height: int

    @classmethod
    def of(cls, scene: Scene) -> Grid:
        x0, res, _, y0, _, neg_res = scene.manifest["grid"]["transform"]
        assert neg_res == -res
        g = scene.manifest["grid"]
        return cls(x0, y0, res, g["width"], g["height"])

    def centre(self, rows, cols) -> tuple[np.ndarray, np.ndarray]:
        """World x, y (m) of cell centres."""
        rows, cols = np.asarray(rows, np.float64), np.asarray(cols, np.float64)
        return self.left + (cols + 0.5) * self.res, self.top - (rows + 0.5) * self.res

    def cell_id(self, rows, cols) -> np.ndarray:
        return np.asarray(rows, np.int64) * self.width + np.asarray(cols, np.int64)


def batch_at_cells(
    grid: Grid, batch_id: str, rows, cols, cost, range_m, jitter: np.ndarray | None = None
) -> SampleBatch:
    """Samples at cell centres (optionally moved within the cell by `jitter` (n, 2) in
    [-0.45, 0.45] pixels), in the scene CRS."""
    x, y = grid.centre(rows, cols)
    if jitter is not None:
        x = x + jitter[:, 0] * grid.res
        y = y + jitter[:, 1] * grid.res
    n = len(x)
    return SampleBatch(
        batch_id,
        np.asarray(x, np.float64),
        np.asarray(y, np.float64),
        np.broadcast_to(np.asarray(cost, np.float64), (n,)).copy(),
        np.broadcast_to(np.asarray(range_m, np.float64), (n,)).copy(),
    )


# --- the ledger rule, written out ---------------------------------------------------------


@dataclass
class Samples:
    """A flat sample log: x, y (m, scene CRS), cost, range_m (n,)."""

    x: np.ndarray
    y: np.ndarray
    cost: np.ndarray
    range_m: np.ndarray

    def __len__(self) -> int:
        return len(self.x)

    def take(self, idx) -> Samples:
        return Samples(self.x[idx], self.y[idx], self.cost[idx], self.range_m[idx])

    def batch(self, batch_id: str) -> SampleBatch:
        return SampleBatch(batch_id, self.x, self.y, self.cost, self.range_m)

    def batches(self, sizes: list[int], prefix: str) -> Iterator[SampleBatch]:
        start = 0
        for i, size in enumerate(sizes):
            yield self.take(slice(start, start + size)).batch(f"{prefix}-{i}")
            start += size
        assert start == len(self)


def reference_examples(
    grid: Grid, samples: Samples, max_range_m: float, bucket_m: float
) -> dict[int, tuple[int, list[float]]]:
    """{cell: (best bucket, [ln cost of every estimate in it])} by the rule of DESIGN.md §2,
    one sample at a time in plain Python: usable samples are finite, inside the scene, with
    0 < cost <= 1e6 and 0 <= range <= max range; ln cost uses cost clipped to [16, 65535]."""
    ledger: dict[int, tuple[int, list[float]]] = {}
    for x, y, cost, rng in zip(samples.x, samples.y, samples.cost, samples.range_m, strict=True):
        if not all(math.isfinite(v) for v in (x, y, rng)) or rng < 0:
            continue
        if not (math.isfinite(cost) and 0 < cost <= 1e6) or rng > max_range_m:
            continue
        col = math.floor((x - grid.left) / grid.res)
        row = math.floor((grid.top - y) / grid.res)
        if not (0 <= row < grid.height and 0 <= col < grid.width):
            continue
        cell = row * grid.width + col
        bucket = math.floor(rng / bucket_m)
        label = math.log(min(max(cost, 16.0), 65535.0))
        best = ledger.get(cell)
        if best is None or bucket < best[0]:
            ledger[cell] = (bucket, [label])
        elif bucket == best[0]:
            best[1].append(label)
    return ledger


@dataclass
class ReferenceStats:
    G: np.ndarray
    b: np.ndarray
    yy: float
    n: float
    sy: float


def reference_stats(features: np.ndarray, cells, y) -> ReferenceStats:
    """Data statistics of examples y (m,) at cells (m,) from the (rows, cols, k) features."""
    flat = features.reshape(-1, features.shape[-1])
    X = flat[np.asarray(cells, np.int64)]
    y = np.asarray(y, np.float64)
    assert np.isfinite(X).all(), "reference examples must lie on cells with features"
    return ReferenceStats(X.T @ X, X.T @ y, float(y @ y), float(len(y)), float(y.sum()))


def reference_from_ledger(features: np.ndarray, ledger: dict) -> ReferenceStats:
    cells = np.array(sorted(ledger), np.int64)
    y = np.array([np.mean(ledger[c][1]) for c in cells])
    return reference_stats(features, cells, y)


def assert_stats_close(stats, ref, rtol: float) -> None:
    """Statistics equal up to rtol relative to each term's magnitude."""
    scale = max(1.0, float(np.abs(ref.G).max()))
    np.testing.assert_allclose(stats.G, ref.G, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(stats.b, ref.b, rtol=rtol, atol=rtol * max(1.0, abs(ref.yy)))
    assert math.isclose(stats.yy, ref.yy, rel_tol=rtol, abs_tol=rtol)
    assert math.isclose(stats.n, ref.n, rel_tol=0, abs_tol=1e-9)
    assert math.isclose(stats.sy, ref.sy, rel_tol=rtol, abs_tol=rtol * max(1.0, abs(ref.yy)))


def assert_same_stats(a, b, rtol: float = 1e-9) -> None:
    """Two SufficientStats agree to rtol (e.g. a replayed log against the original)."""
    assert_stats_close(a, ReferenceStats(b.G, b.b, b.yy, b.n, b.sy), rtol)


def assert_same_rows(a, b, rtol: float = 1e-12) -> None:
    """Two sets of ledger rows (CellExamples, by cell) are the same examples."""
    order_a, order_b = np.argsort(a.cells), np.argsort(b.cells)
    np.testing.assert_array_equal(a.cells[order_a], b.cells[order_b])
    np.testing.assert_array_equal(a.bucket[order_a], b.bucket[order_b])
    np.testing.assert_array_equal(a.count[order_a], b.count[order_b])
    np.testing.assert_allclose(a.sum_y[order_a], b.sum_y[order_b], rtol=rtol)


def dense_posterior(stats, alpha, noise_var: float) -> tuple[np.ndarray, np.ndarray]:
    """β̂ (k,) and V (k, k) with explicit inverses: V = inv(diag(α) + G/s²), β̂ = V b/s²."""
    k = stats.b.shape[0]
    V = np.linalg.inv(
        np.diag(np.broadcast_to(np.asarray(alpha, np.float64), k)) + stats.G / noise_var
    )
    return V @ stats.b / noise_var, V


def _distribution(row: np.ndarray) -> np.ndarray:
    """F at the grid points (T + 2,) of estimates row (T,): clipped to [0, 1], made
    non-decreasing, 0 and 1 at the grid's ends."""
    return np.maximum.accumulate(np.clip(np.concatenate([[0.0], row, [1.0]]), 0, 1))


def reference_cdf(cdf: np.ndarray, grid: np.ndarray, values: np.ndarray) -> np.ndarray:
    """F (n,) at values (n,) of the piecewise-linear distribution functions given by
    estimates cdf (n, T) at the interior points of grid (T + 2,) (`_distribution`),
    evaluated by np.interp."""
    return np.array(
        [np.interp(v, grid, _distribution(row)) for row, v in zip(cdf, values, strict=True)]
    )


def reference_median(cdf: np.ndarray, grid: np.ndarray, fine: int = 90001) -> np.ndarray:
    """Medians (n,) of the distribution functions of `reference_cdf`: the first point of a
    fine grid where F reaches ½ — a search, not the service's crossing formula."""
    values = np.linspace(grid[0], grid[-1], fine)
    return np.array(
        [values[np.argmax(np.interp(values, grid, _distribution(row)) >= 0.5)] for row in cdf]
    )


# --- a random sample log on a patch of the scene ----------------------------------------------


def random_log(
    grid: Grid, n: int, seed: int, rows=(40, 60), cols=(60, 90), max_range: float = 12.0
) -> Samples:
    """n estimates on a small patch, so cells are hit many times at many ranges (replacements,
    averages and farther estimates all happen), ranges in [0, max_range] m on a 0.25 m lattice
    (bucket edges are hit exactly), costs across the whole scale."""
    rng = np.random.default_rng(seed)
    r = rng.integers(*rows, n)
    c = rng.integers(*cols, n)
    jitter = rng.uniform(-0.45, 0.45, (n, 2))
    x, y = grid.centre(r, c)
    x, y = x + jitter[:, 0] * grid.res, y + jitter[:, 1] * grid.res
    cost = np.exp(rng.uniform(math.log(10.0), math.log(80000.0), n))
    range_m = np.round(rng.uniform(0.0, max_range, n) * 4.0) / 4.0
    return Samples(x, y, cost, range_m)


# --- PostgreSQL ------------------------------------------------------------------------------


@contextmanager
def postgres_schema(base_url: str) -> Iterator[str]:
    """A fresh schema for one test session: yields a URL whose connections use it (search_path)
    and drops it, with everything in it, afterwards."""
    schema = f"mollsvc_test_{uuid.uuid4().hex[:10]}"
    engine = create_engine(base_url.replace("postgresql://", "postgresql+psycopg://", 1))
    with engine.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    sep = "&" if "?" in base_url else "?"
    try:
        yield f"{base_url}{sep}options=-csearch_path%3D{schema}"
    finally:
        with engine.begin() as conn:
            conn.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        engine.dispose()


def postgres_base_url() -> str | None:
    return os.environ.get(POSTGRES_ENV) or None
