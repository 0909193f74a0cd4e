"""Misalignment search: the evidence of every shift at once vs a refit per shift.

Scene: Dubai tile 5, image_part_005 (real satellite RGB: roads, buildings, planted strips,
water) with its class mask, on an assigned 0.35 m grid (the pixel size is not stated; 0.35 m
is the proposal's step, so the default ±6.3 m search is 37×37 shifts of one cell). Features:
the default set with 12 mixture components instead of 6, so that k = 20 (hue sin/cos,
saturation, value, gabor, mean and std of intensity, gmm_0…gmm_11, const).
Examples: every cell within 12 m of a polyline over the roads and buildings (one per cell);
label = ln of the class cost (bench_ingest's table) of the imagery cell under a true offset of
3.85 m west, 4.9 m north (shift_cells: 14 rows up, 11 columns left), with log-normal noise.

Ours: `search_alignment` with each method ("runs", the default, "fft", "gather"); features
read per chunk through the paging cache (`RasterReader.read_values`, as the service would),
quantum 1/127.
Reference: a refit per shift, one shift at a time: gather the shifted features, learn them
into `SufficientStats`, `log_evidence`. Gathered two ways: through the service's path
(`RasterReader.gather` + float64, what `MissionService.cell_features` does), and by numpy
fancy indexing of the whole feature stack already in memory (the fastest refit there is).
Every example lies at least the search margin inside the scene, so the references need no
pass to drop examples (ours still checks).

The pooled model (`groups`: the sums per mixture component, assembled into the pooled
design's statistics, k + k·c = 260 weights): ours with the default method against a refit
per shift of the same expansion (`FeatureMap(…, "pooled")` of the in-memory stack), timed on
REFIT_SAMPLE shifts spread over the grid and scaled to all of them.

Run: .venv/bin/python benchmarks/bench_alignment.py
BLAS and scipy.fft use THREADS threads on both sides; ours is the best of a few runs, a
reference S times the median of its S refits (each reference makes one full pass; together
they take about a minute).
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import scipy.fft
from rasterio.crs import CRS
from rasterio.windows import Window
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ingest import NOISE_SIGMA, class_costs
from common import SHARED_DATA, print_table

from mollsvc.alignment import (
    DEFAULT_METHOD,
    METHODS,
    AlignmentOffset,
    AlignmentResult,
    ShiftGrid,
    search_alignment,
)
from mollsvc.costs import to_log_cost
from mollsvc.features import FeatureParams
from mollsvc.learning import FeatureMap, SufficientStats, log_evidence
from mollsvc.sample import SampleScene
from mollsvc.service.features import FEATURE_SCALE, feature_layer_name
from mollsvc.service.missions import Hyperparameters, shift_cells
from mollsvc.service.scenes import ingest
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.reader import RasterReader

THREADS = 2
DUBAI = SHARED_DATA / "dubai"
IMAGE = DUBAI / "tile_5" / "images" / "image_part_005.jpg"
MASK = DUBAI / "tile_5" / "masks" / "image_part_005.png"
PIXEL_M = 0.35
ORIGIN = (299_950.0, 2_780_050.0)  # multiples of 0.35 m: the grid is not resampled
MIXTURE_COMPONENTS = 12
TRUE_OFFSET = (-3.85, 4.9)  # east, north (m): the imagery lies 3.85 m W, 4.9 m N
SWATH_M = 12.0
# (row, col) of the polyline: along the coast road, past the buildings, down the curve
PATH_ROW_COL = [(280, 60), (470, 300), (620, 560), (760, 740), (930, 780)]
HYPER = Hyperparameters()
REPEATS = {"runs": 7, "fft": 5, "gather": 2}  # ours: best of
POOLED_REPEATS = 3
REFIT_SAMPLE = 15  # shifts refitted for the pooled reference


def make_scene(data_dir: Path) -> RasterReader:
    """Ingest the image with k = 20 features; the reader of its feature stack."""
    from tiles.store import SceneStore

    scene = ingest(
        SceneStore(data_dir),
        "dubai-t5-5",
        [InputRaster("image", IMAGE)],
        assigned=AssignedGeoref(CRS.from_epsg(32640), PIXEL_M, ORIGIN),
        params=FeatureParams(mixture_components=MIXTURE_COMPONENTS),
    )
    return scene.reader(feature_layer_name(scene.manifest["default_feature_set"]))


def swath(shape: tuple[int, int], margin: int) -> tuple[np.ndarray, np.ndarray]:
    """Cells (rows, cols) of a swath 2·SWATH_M wide along the polyline, `margin` inside."""
    drawn = np.zeros(shape, np.uint8)
    points = np.array(PATH_ROW_COL, np.int32)[:, ::-1].copy()  # OpenCV points are (x, y)
    width = 2 * round(SWATH_M / PIXEL_M) + 1
    cv2.polylines(drawn, [points], isClosed=False, color=1, thickness=width)
    drawn[:margin], drawn[-margin:], drawn[:, :margin], drawn[:, -margin:] = 0, 0, 0, 0
    return np.nonzero(drawn)


def labels(
    rows: np.ndarray, cols: np.ndarray, offset: tuple[float, float], seed: int = 0
) -> np.ndarray:
    """ln cost (m,) of the class of each cell's imagery under `offset` (east, north m), with
    log-normal noise."""
    sample = SampleScene("bench", IMAGE, MASK, DUBAI / "legend.json", "EPSG:32640", PIXEL_M, ORIGIN)
    cost = class_costs(sample)
    d_row, d_col = shift_cells(*offset, PIXEL_M)
    noise = np.random.default_rng(seed).lognormal(0.0, NOISE_SIGMA, len(rows))
    return to_log_cost(cost[rows + d_row, cols + d_col] * noise)


def refit_per_shift(
    gather: Callable[[np.ndarray, np.ndarray], np.ndarray],
    rows: np.ndarray,
    cols: np.ndarray,
    y: np.ndarray,
    grid: ShiftGrid,
) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: log evidence (S,) by one refit per shift, and each refit's seconds (S,)."""
    alpha, noise_var = HYPER.alpha, HYPER.sigma_l**2 + HYPER.sigma_g**2
    out, seconds = np.empty(grid.size), np.empty(grid.size)
    for s, (d_row, d_col) in enumerate(zip(*grid.cells(), strict=True)):
        t0 = time.perf_counter()
        X = gather(rows + d_row, cols + d_col)
        st = SufficientStats.zeros(X.shape[1]).learn(X, y)
        out[s] = log_evidence(st.G, st.b, st.yy, st.n, alpha, noise_var)
        seconds[s] = time.perf_counter() - t0
    return out, seconds


def pooled_map(k: int) -> FeatureMap:
    """The pooled learner's expansion of the k stored bands (raw, gmm_0…gmm_11, const)."""
    c = MIXTURE_COMPONENTS
    names = (*(f"raw_{i}" for i in range(k - c - 1)), *(f"gmm_{g}" for g in range(c)), "const")
    return FeatureMap(names, None, "pooled")


def refit_pooled(
    stack: np.ndarray, fmap: FeatureMap, rows, cols, y, grid: ShiftGrid, shifts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The pooled model's log evidence and seconds (len(shifts),) by one refit per shift."""
    alpha, noise_var = HYPER.alpha, HYPER.sigma_l**2 + HYPER.sigma_g**2
    d_rows, d_cols = grid.cells(shifts)
    out, seconds = np.empty(len(shifts)), np.empty(len(shifts))
    for s, (d_row, d_col) in enumerate(zip(d_rows, d_cols, strict=True)):
        t0 = time.perf_counter()
        X = fmap(stack[rows + d_row, cols + d_col])
        st = SufficientStats.zeros(X.shape[1]).learn(X, y)
        out[s] = log_evidence(st.G, st.b, st.yy, st.n, alpha, noise_var)
        seconds[s] = time.perf_counter() - t0
    return out, seconds


def _fmt(offset: AlignmentOffset) -> str:
    return f"({offset.east_m:.2f}, {offset.north_m:.2f})"


def main() -> None:
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        reader = make_scene(Path(tmp))
        grid = ShiftGrid.from_metres(PIXEL_M)
        rows, cols = swath((reader.height, reader.width), grid.margin)
        y = labels(rows, cols, TRUE_OFFSET)
        stack = reader.read(Window(0, 0, reader.width, reader.height))
        k = stack.shape[0]
        in_memory = np.moveaxis(np.ma.getdata(stack).astype(np.float64) / 127.0, 0, -1)

        def read_window(row0: int, col0: int, height: int, width: int) -> np.ma.MaskedArray:
            values = reader.read_values(Window(col0, row0, width, height))
            return values.astype(np.float64)

        def gather_service(r: np.ndarray, c: np.ndarray) -> np.ndarray:
            values = reader.gather(r, c)
            assert not np.ma.getmaskarray(values).any()
            return np.ma.getdata(values).astype(np.float64)

        fmap = pooled_map(k)

        def search(method: str, labels_y: np.ndarray = y, groups=None) -> AlignmentResult:
            return search_alignment(
                read_window,
                rows,
                cols,
                labels_y,
                HYPER.alpha,
                HYPER.sigma_l**2 + HYPER.sigma_g**2,
                resolution=PIXEL_M,
                method=method,
                quantum=FEATURE_SCALE,
                groups=groups,
            )

        with threadpool_limits(THREADS), scipy.fft.set_workers(THREADS):
            results = {m: search(m) for m in METHODS}
            unshifted = search(DEFAULT_METHOD, labels(rows, cols, (0.0, 0.0)))
            times = {
                m: min(timeit.repeat(lambda m=m: search(m), number=1, repeat=REPEATS[m]))
                for m in METHODS
            }
            memory_ev, t_memory = refit_per_shift(lambda r, c: in_memory[r, c], rows, cols, y, grid)
            service_ev, t_service = refit_per_shift(gather_service, rows, cols, y, grid)
            pooled = search(DEFAULT_METHOD, groups=fmap.clusters)
            t_pooled = min(
                timeit.repeat(
                    lambda: search(DEFAULT_METHOD, groups=fmap.clusters),
                    number=1,
                    repeat=POOLED_REPEATS,
                )
            )
            sample = np.linspace(0, grid.size - 1, REFIT_SAMPLE).round().astype(np.int64)
            pooled_ev, t_pooled_refit = refit_pooled(in_memory, fmap, rows, cols, y, grid, sample)
    case = f"{grid.shape[0]}×{grid.shape[1]} shifts, {len(y):,} examples, k={k}"
    table = []
    references = (("RasterReader.gather", t_service), ("in-memory gather", t_memory))
    for ref_name, per_shift in references:
        # S × the median refit: robust to load spikes, as a best-of is for ours
        t_ref = grid.size * float(np.median(per_shift))
        for m in METHODS:
            table.append(
                (
                    f"{case}: {m} vs refit per shift ({ref_name})",
                    f"{times[m]:.2f} s",
                    f"{t_ref:.1f} s",
                    f"{t_ref / times[m]:.0f}×",
                )
            )
    t_ref = grid.size * float(np.median(t_pooled_refit))
    table.append(
        (
            f"{case}, pooled ({fmap.dim} weights): {DEFAULT_METHOD} vs refit per shift "
            "(in-memory gather)",
            f"{t_pooled:.2f} s",
            f"{t_ref:.1f} s",
            f"{t_ref / t_pooled:.0f}×",
        )
    )
    print_table("Misalignment search (ratio: times faster)", table)
    notes = []
    for name, ev in (("in-memory", memory_ev), ("RasterReader.gather", service_ev)):
        ref_best = int(np.argmax(ev))
        for m, res in results.items():
            diff = np.abs(res.surface.ravel() - ev).max()
            same = int(np.argmax(res.surface)) == ref_best
            notes.append(
                f"{m} vs refit ({name}): same argmax {same}, max |Δ log evidence| {diff:.1e} nats"
            )
    res = results[DEFAULT_METHOD]
    notes.append(
        f"{DEFAULT_METHOD} (the default): imposed offset {TRUE_OFFSET} m (E, N): found "
        f"{_fmt(res.best_on_grid)} on the grid, "
        f"{_fmt(res.best)} refined; gain over zero shift {res.gain_nats:.0f} nats; "
        f"{res.n_examples:,} examples, {res.n_dropped} dropped"
    )
    notes.append(
        f"no offset imposed: found {_fmt(unshifted.best_on_grid)} on the grid, "
        f"{_fmt(unshifted.best)} refined (gain {unshifted.gain_nats:.0f} nats) — the mask's "
        "own registration on its image along this path, which the imposed offset adds to"
    )
    diff = np.abs(pooled.surface.ravel()[sample] - pooled_ev).max()
    notes.append(
        f"pooled: found {_fmt(pooled.best_on_grid)} on the grid, {_fmt(pooled.best)} refined "
        f"(gain {pooled.gain_nats:.0f} nats); vs its refit on {REFIT_SAMPLE} shifts max "
        f"|Δ log evidence| {diff:.1e} nats; reference = S × their median seconds"
    )
    notes.append(
        "reference = S × median seconds of one refit; the full passes took "
        f"{t_service.sum():.1f} s (RasterReader.gather) and {t_memory.sum():.1f} s (in memory)"
    )
    notes.append(
        "the RasterReader.gather refit reads float32-decoded features (stored · float32(1/127)); "
        "ours and the in-memory refit use stored / 127 exactly, hence its larger Δ"
    )
    notes.append(
        f"threads: {THREADS} (BLAS via threadpoolctl, scipy.fft workers); 1-min load average "
        f"{load_before:.1f} before, {os.getloadavg()[0]:.1f} after on {os.cpu_count()} CPUs"
    )
    for note in notes:
        print(f"- {note}")


if __name__ == "__main__":
    main()
