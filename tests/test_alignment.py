"""The all-shifts misalignment search against a refit per shift, on real imagery.

Scene: the bundled sample (a real Dubai satellite image with its class mask, CC0) on its
assigned 0.5 m grid, features fitted on it with a small mixture sample. References: the
feature COG read straight with rasterio (`missions_helpers.feature_raster`), one
`SufficientStats.learn` + `log_evidence` per shift, the mission service's own `shift_cells`
and `cell_features`.

Labels for the recovery test come from the class mask (class → cost as in
../shared/data/README.md, ln through `mollsvc.costs`) at the imagery location of each cell
under a known misregistration: 3.85 m west and 4.9 m north, i.e. the mission offset
(east, north) = (-3.85, 4.9), (-7.7, -9.8) cells in (col, row). A cell's label is the mean ln
cost over its footprint on the mask (area weights of the 2×2 mask pixels it overlaps), as a
perception system averaging its estimates over the cell would report.
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from missions_helpers import feature_raster
from PIL import Image
from rasterio.crs import CRS
from rasterio.windows import Window

from mollsvc.alignment import (
    DEFAULT_METHOD,
    METHODS,
    ShiftGrid,
    ShiftStats,
    alignment_from_stats,
    combine_shift_stats,
    pooled_statistics,
    refine_peak,
    search_alignment,
    shift_statistics,
)
from mollsvc.alignment.kernels import runs_stats
from mollsvc.costs import to_log_cost
from mollsvc.features import FeatureParams
from mollsvc.learning import FeatureMap, SufficientStats, log_evidence
from mollsvc.sample import sample_scene
from mollsvc.service.features import FEATURE_SCALE, feature_layer_name
from mollsvc.service.missions import MissionService, shift_cells
from mollsvc.service.scenes import ingest
from mollsvc.store import MissionStore
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import Scene, SceneStore

ALPHA, NOISE_VAR = 0.37, 0.41**2 + 0.23**2  # deliberately not the defaults
TRUE_OFFSET = (-3.85, 4.9)  # east, north (m)
CLASS_COST = {
    "Road": 16.0,
    "Land (unpaved)": 32.0,
    "Vegetation": 10000.0,
    "Building": 65535.0,
    "Water": 65535.0,
    "Unlabeled": math.nan,
}
# (row, col) polyline over the south-west of the sample: along a road between blocks of
# buildings, then south towards the scene edge. Along it the mask lies within a cell of its
# image (checked below); elsewhere in this image it is off by up to a metre.
PATH_ROW_COL = [(750, 230), (760, 460), (1000, 470)]
SWATH_CELLS = 24  # 12 m at 0.5 m


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    sample = sample_scene()
    return ingest(
        SceneStore(tmp_path_factory.mktemp("alignment")),
        sample.name,
        [InputRaster("image", sample.image)],
        assigned=AssignedGeoref(
            CRS.from_user_input(sample.crs), sample.pixel_size_m, sample.origin
        ),
        params=FeatureParams(mixture_samples=4000, seed=3),
    )


@pytest.fixture(scope="module")
def features(scene: Scene) -> np.ndarray:
    """(rows, cols, k) stored / 127, NaN where no data, read with rasterio."""
    return feature_raster(scene, scene.manifest["default_feature_set"])


def window_reader(scene: Scene):
    """read_window over the paging cache: exact stored / 127 values, masked where no data."""
    reader = scene.reader(feature_layer_name(scene.manifest["default_feature_set"]))

    def read_window(row0: int, col0: int, height: int, width: int) -> np.ma.MaskedArray:
        stored = reader.read(Window(col0, row0, width, height))
        return np.ma.MaskedArray(np.ma.getdata(stored) / 127.0, mask=np.ma.getmaskarray(stored))

    return read_window


def mask_log_cost() -> np.ndarray:
    """ln cost (rows, cols) of the bundled class mask; NaN where unlabeled."""
    sample = sample_scene()
    legend = json.loads(Path(sample.legend).read_text())["mask_rgb_to_class"]
    with Image.open(sample.labels) as im:
        rgb = np.asarray(im.convert("RGB")).astype(np.int64)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    cost = np.full(code.shape, math.nan)
    for colour, name in legend.items():
        r, g, b = (int(v) for v in colour.strip("()").split(","))
        cost[code == (r << 16 | g << 8 | b)] = CLASS_COST[name]
    return np.where(np.isfinite(cost), to_log_cost(np.nan_to_num(cost, nan=16.0)), math.nan)


def swath(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Cells (rows, cols) of a 24 m wide swath along PATH_ROW_COL (12 m either side)."""
    drawn = np.zeros(shape, np.uint8)
    points = np.array(PATH_ROW_COL, np.int32)[:, ::-1].copy()  # OpenCV points are (x, y)
    cv2.polylines(drawn, [points], isClosed=False, color=1, thickness=2 * SWATH_CELLS + 1)
    return np.nonzero(drawn)


def labels_under(offset: tuple[float, float], rows, cols, resolution: float) -> np.ndarray:
    """Mean ln cost over each cell's footprint on the mask displaced by `offset` (east,
    north m): rows move by -north/res, cols by east/res. NaN if it touches unlabeled mask."""
    ln_cost = mask_log_cost()
    d_row, d_col = -offset[1] / resolution, offset[0] / resolution
    r0, c0 = math.floor(d_row), math.floor(d_col)
    fr, fc = d_row - r0, d_col - c0
    y = np.zeros(len(rows))
    for (dr, wr), (dc, wc) in itertools.product(((0, 1 - fr), (1, fr)), ((0, 1 - fc), (1, fc))):
        y += wr * wc * ln_cost[rows + r0 + dr, cols + c0 + dc]
    return y


def refit_per_shift(features: np.ndarray, rows, cols, y, grid: ShiftGrid):
    """Reference: (log evidence (S,), G (S, k, k), b (S, k), kept (m,)) by one refit per
    shift, over the examples whose features exist inside the scene at every shift."""
    height, width, k = features.shape
    d_rows, d_cols = grid.cells()
    kept = np.ones(len(rows), bool)
    for d_row, d_col in zip(d_rows, d_cols, strict=True):
        r, c = rows + d_row, cols + d_col
        inside = (r >= 0) & (r < height) & (c >= 0) & (c < width)
        kept &= inside
        kept[inside] &= np.isfinite(features[r[inside], c[inside]]).all(axis=1)
    evidence, G, b = [], [], []
    for d_row, d_col in zip(d_rows, d_cols, strict=True):
        stats = SufficientStats.zeros(k).learn(
            features[rows[kept] + d_row, cols[kept] + d_col], y[kept]
        )
        evidence.append(log_evidence(stats.G, stats.b, stats.yy, stats.n, ALPHA, NOISE_VAR))
        G.append(stats.G)
        b.append(stats.b)
    return np.array(evidence), np.array(G), np.array(b), kept


def random_examples(seed: int, rows: tuple[int, int], cols: tuple[int, int], m: int):
    rng = np.random.default_rng(seed)
    return (
        rng.integers(*rows, m),
        rng.integers(*cols, m),
        rng.normal(4.0, 1.5, m),  # ln cost
    )


# --- the shift grid --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("resolution", "extent_m", "step_m"), [(0.5, 6.3, None), (0.35, 6.3, 0.35), (0.5, 3.0, 1.1)]
)
def test_every_grid_offset_maps_back_to_its_cell_shift_through_shift_cells(
    resolution, extent_m, step_m
):
    grid = ShiftGrid.from_metres(resolution, extent_m, step_m)
    east, north = grid.metres()
    d_row, d_col = grid.cells()
    got = np.array([shift_cells(e, n, resolution) for e, n in zip(east, north, strict=True)])
    np.testing.assert_array_equal(got, np.stack([d_row, d_col], axis=1))
    assert np.all(np.abs(east) <= extent_m + 1e-9) and np.all(np.abs(north) <= extent_m + 1e-9)
    # north positive is a row decrease; the surface runs south down its rows
    i, j = np.unravel_index(np.arange(grid.size), grid.shape)
    assert np.all(np.diff(north.reshape(grid.shape), axis=0) < 0)
    np.testing.assert_array_equal(d_row, (i - grid.n_steps) * grid.step_cells)
    np.testing.assert_array_equal(d_col, (j - grid.n_steps) * grid.step_cells)
    assert d_row[grid.zero_index] == d_col[grid.zero_index] == 0


def test_the_step_is_rounded_to_whole_cells_and_the_default_is_one_cell():
    assert ShiftGrid.from_metres(0.5).shape == (25, 25)  # ±6.3 m at 0.5 m: ±12 cells
    assert ShiftGrid.from_metres(0.35).shape == (37, 37)  # the proposal's grid
    coarse = ShiftGrid.from_metres(0.5, 6.3, 1.1)
    assert (coarse.step_cells, coarse.step_m, coarse.n_steps) == (2, 1.0, 6)
    assert ShiftGrid.from_metres(0.5, 6.3, 0.2).step_cells == 1  # finer than a cell: one cell


# --- statistics for all shifts equal a refit per shift ----------------------------------


@pytest.mark.parametrize("quantum", [None, FEATURE_SCALE])
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(("step_m", "chunk_cells"), [(0.5, 256), (1.0, 30)])
def test_statistics_of_every_shift_equal_a_refit_per_shift(
    scene, features, method, quantum, step_m, chunk_cells
):
    grid = ShiftGrid.from_metres(scene.grid.resolution, 2.0, step_m)
    rows, cols, y = random_examples(1, (300, 380), (500, 620), 2500)
    stats = shift_statistics(
        window_reader(scene),
        rows,
        cols,
        y,
        grid,
        method=method,
        quantum=quantum,
        chunk_cells=chunk_cells,
        shift_block=7,
    )
    evidence, G, b, kept = refit_per_shift(features, rows, cols, y, grid)
    assert kept.all() and stats.n == len(y) and stats.n_dropped == 0
    np.testing.assert_allclose(stats.G, G, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(stats.b, b, rtol=1e-12, atol=1e-9)
    assert math.isclose(stats.yy, float(y @ y), rel_tol=1e-13)
    np.testing.assert_allclose(stats.log_evidence(ALPHA, NOISE_VAR), evidence, rtol=0, atol=1e-8)


def pooled_map(k: int) -> FeatureMap:
    """The pooled learner's expansion of the sample's k stored bands (raw, gmm_*, const)."""
    c = FeatureParams().mixture_components
    names = (*(f"raw_{i}" for i in range(k - c - 1)), *(f"gmm_{g}" for g in range(c)), "const")
    return FeatureMap(names, None, "pooled")


@pytest.mark.parametrize("method", METHODS)
def test_statistics_by_component_give_the_pooled_models_evidence_of_a_refit_per_shift(
    scene, features, method
):
    """Grouped by the component of largest membership at each shifted cell, the sums of
    every method assemble into the pooled design's statistics: one refit per shift of
    `FeatureMap(…, "pooled")` rows (the learner's own expansion) gives the same evidence."""
    grid = ShiftGrid.from_metres(scene.grid.resolution, 1.5)
    rows, cols, y = random_examples(4, (300, 380), (500, 620), 2000)
    fmap = pooled_map(features.shape[2])
    stats = shift_statistics(
        window_reader(scene),
        rows,
        cols,
        y,
        grid,
        method=method,
        quantum=FEATURE_SCALE,
        groups=fmap.clusters,
        shift_block=5,
    )
    c, k = len(fmap.clusters), features.shape[2]
    assert stats.grouped and stats.G.shape == (grid.size, c, k, k) and stats.n == len(y)
    evidence, Gs = [], []
    for d_row, d_col in zip(*grid.cells(), strict=True):
        ref = SufficientStats.zeros(fmap.dim).learn(fmap(features[rows + d_row, cols + d_col]), y)
        evidence.append(log_evidence(ref.G, ref.b, ref.yy, ref.n, ALPHA, NOISE_VAR))
        Gs.append(ref.G)
    np.testing.assert_allclose(pooled_statistics(stats.G, stats.b)[0], Gs, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(stats.log_evidence(ALPHA, NOISE_VAR), evidence, rtol=0, atol=1e-7)
    # every example falls in exactly one component at every shift
    np.testing.assert_allclose(stats.G[:, :, -1, -1].sum(axis=1), len(y))


@pytest.mark.parametrize("method", METHODS)
def test_examples_without_features_at_some_shift_are_dropped_for_every_shift(
    scene, features, method
):
    """Examples near the scene's top-left corner: those whose shifted cells leave the scene
    (or land on its no-data border) are left out at every shift, and counted."""
    grid = ShiftGrid.from_metres(scene.grid.resolution, 3.0)
    rows, cols, y = random_examples(2, (-3, 40), (-3, 40), 1500)
    stats = shift_statistics(
        window_reader(scene), rows, cols, y, grid, method=method, quantum=FEATURE_SCALE
    )
    evidence, G, _, kept = refit_per_shift(features, rows, cols, y, grid)
    assert 0 < stats.n_dropped == (~kept).sum() < len(y)
    assert stats.n == kept.sum()
    np.testing.assert_allclose(stats.G, G, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(stats.log_evidence(ALPHA, NOISE_VAR), evidence, rtol=0, atol=1e-8)


@pytest.mark.parametrize("method", METHODS)
def test_blocks_of_shifts_and_parts_of_the_examples_combine_to_the_whole(scene, method):
    """Blocks of shifts in any order (for "runs" and "fft": parts of several grid rows),
    whole grid rows, and halves of the examples."""
    grid = ShiftGrid.from_metres(scene.grid.resolution, 2.0)
    rows, cols, y = random_examples(3, (-3, 60), (400, 470), 2000)
    read = window_reader(scene)

    def stats(part=slice(None), shifts=None):
        return shift_statistics(
            read,
            rows[part],
            cols[part],
            y[part],
            grid,
            shift_indices=shifts,
            method=method,
            quantum=FEATURE_SCALE,
        )

    whole = stats()
    scattered = np.array_split(np.random.default_rng(0).permutation(grid.size), 3)
    grid_rows = np.array_split(np.arange(grid.size).reshape(grid.shape), 4)
    parts = {
        "scattered shifts": [stats(shifts=idx) for idx in scattered],
        "grid rows": [stats(shifts=block.ravel()) for block in grid_rows],
        "examples": [stats(part) for part in (slice(0, 700), slice(700, None))],
    }
    for name, blocks in parts.items():
        combined = combine_shift_stats(blocks)
        np.testing.assert_array_equal(combined.indices, np.arange(grid.size), err_msg=name)
        np.testing.assert_allclose(combined.G, whole.G, rtol=1e-12, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(combined.b, whole.b, rtol=1e-12, atol=1e-9, err_msg=name)
        assert (combined.n, combined.n_dropped) == (whole.n, whole.n_dropped)
    assert whole.n_dropped > 0
    with pytest.raises(ValueError, match="different example sets"):
        combine_shift_stats([parts["scattered shifts"][0], parts["examples"][0]])


@pytest.mark.parametrize("method", METHODS)
def test_long_runs_columns_stacked_duplicates_and_lone_examples_equal_a_refit(
    scene, features, method
):
    """Runs longer than a chunk (cut into pieces), a column (runs of one cell), a block
    with three examples on every cell, and a lone example."""
    grid = ShiftGrid.from_metres(scene.grid.resolution, 2.0)
    line = (np.full(160, 300), np.arange(400, 560))
    column = (np.arange(250, 330), np.full(80, 600))
    block = tuple(np.repeat(a.ravel(), 3) for a in np.mgrid[200:205, 450:455])
    lone = (np.array([420]), np.array([700]))
    rows, cols = (np.concatenate(a) for a in zip(line, column, block, lone, strict=True))
    y = np.random.default_rng(6).normal(4.0, 1.5, len(rows))
    stats = shift_statistics(
        window_reader(scene),
        rows,
        cols,
        y,
        grid,
        method=method,
        quantum=FEATURE_SCALE,
        chunk_cells=30,
    )
    evidence, G, b, kept = refit_per_shift(features, rows, cols, y, grid)
    assert kept.all() and stats.n == len(y)
    np.testing.assert_allclose(stats.G, G, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(stats.b, b, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(stats.log_evidence(ALPHA, NOISE_VAR), evidence, rtol=0, atol=1e-8)


@pytest.mark.parametrize("total", [133_000, 140_000])
def test_runs_sums_are_exact_on_both_sides_of_the_int32_limit(total):
    """Σ counts · q_max² just below 2³¹ (summed in int32) and above it (in float64): the
    Gram sums equal the integer sums, with every feature at ±127 so G's diagonal nears the
    limit."""
    rng = np.random.default_rng(7)
    margin, k, box = 3, 5, (4, 9)
    data = 127.0 * rng.choice([-1.0, 1.0], (k, box[0] + 2 * margin, box[1] + 2 * margin))
    counts = np.zeros(box, np.int64)
    counts[1, 2:7] = counts[3, 0:9:2] = 1
    counts[1, 2] += total - counts.sum()
    lags = np.arange(2 * margin + 1)
    G, _ = runs_stats(data, counts, np.zeros(box), lags, lags, exact=True)
    q = data.astype(np.int64)
    for a, b in itertools.product(lags, lags):
        x = q[:, a : a + box[0], b : b + box[1]].reshape(k, -1)
        want = (x * counts.reshape(-1)) @ x.T
        np.testing.assert_array_equal(G[a, b], want)
    assert np.all(np.diagonal(G, axis1=-2, axis2=-1) == total * 127**2)


def test_progress_is_reported_after_every_chunk_up_to_one(scene):
    grid = ShiftGrid.from_metres(scene.grid.resolution, 1.0)
    rows, cols, y = random_examples(5, (100, 400), (100, 400), 500)
    reports: list[tuple[float, str]] = []
    shift_statistics(
        window_reader(scene),
        rows,
        cols,
        y,
        grid,
        chunk_cells=64,
        progress=lambda f, msg: reports.append((f, msg)),
    )
    fractions = [f for f, _ in reports]
    assert len(reports) > 1 and fractions == sorted(fractions) and fractions[-1] == 1.0
    assert reports[-1][1] == f"shift statistics: chunk {len(reports)}/{len(reports)}"


# --- the search on real imagery -----------------------------------------------------------


@pytest.fixture(scope="module")
def drive(scene):
    """The swath along PATH_ROW_COL with labels under no offset and under TRUE_OFFSET."""
    res = scene.grid.resolution
    rows, cols = swath(scene.grid.shape)
    y0 = labels_under((0.0, 0.0), rows, cols, res)
    y = labels_under(TRUE_OFFSET, rows, cols, res)
    ok = np.isfinite(y) & np.isfinite(y0)
    return rows[ok], cols[ok], y0[ok], y[ok]


def run_search(scene, rows, cols, y, method: str = DEFAULT_METHOD, groups=None):
    return search_alignment(
        window_reader(scene),
        rows,
        cols,
        y,
        ALPHA,
        NOISE_VAR,
        resolution=scene.grid.resolution,
        method=method,
        quantum=FEATURE_SCALE,
        groups=groups,
    )


def test_along_the_path_the_mask_lies_within_a_cell_of_its_image(scene, drive):
    """What the recovery test stands on: with no offset imposed, the best shift is within a
    cell of zero (the mask's own registration on its image; it is not exact)."""
    rows, cols, y0, _ = drive
    result = run_search(scene, rows, cols, y0)
    assert max(abs(d) for d in result.best_cells) <= 1


def test_recovers_a_known_misregistration_of_real_imagery(scene, drive):
    rows, cols, _, y = drive
    result = run_search(scene, rows, cols, y)
    assert len(rows) > 20_000 and result.n_dropped == 0 and result.n_examples == len(rows)
    assert result.surface.shape == (25, 25)
    step = result.grid.step_m
    grid_error = np.subtract((result.best_on_grid.east_m, result.best_on_grid.north_m), TRUE_OFFSET)
    refined_error = np.subtract((result.best.east_m, result.best.north_m), TRUE_OFFSET)
    assert np.all(np.abs(grid_error) <= step)
    assert np.hypot(*refined_error) <= np.hypot(*grid_error)
    assert result.gain_nats > 1000
    d_true = np.array(shift_cells(*TRUE_OFFSET, scene.grid.resolution))
    assert np.all(np.abs(np.subtract(result.best_cells, d_true)) <= 1)


def test_the_pooled_model_recovers_the_known_misregistration_too(scene, drive, features):
    rows, cols, _, y = drive
    result = run_search(scene, rows, cols, y, groups=pooled_map(features.shape[2]).clusters)
    assert result.model == "pooled" and result.gain_nats > 1000
    d_true = np.array(shift_cells(*TRUE_OFFSET, scene.grid.resolution))
    assert np.all(np.abs(np.subtract(result.best_cells, d_true)) <= 1)
    error = np.subtract((result.best.east_m, result.best.north_m), TRUE_OFFSET)
    assert np.all(np.abs(error) <= result.grid.step_m)


def test_a_mission_applying_the_found_offset_learns_the_statistics_the_search_maximised(
    scene, drive, tmp_path
):
    rows, cols, _, y = drive
    result = run_search(scene, rows, cols, y)
    grid = result.grid
    best = int(np.argmax(result.surface))
    stats = shift_statistics(
        window_reader(scene), rows, cols, y, grid, shift_indices=[best], quantum=FEATURE_SCALE
    )
    service = MissionService(
        SceneStore(scene.folder.parent.parent), MissionStore(f"sqlite:///{tmp_path / 'm.db'}")
    )
    cells = rows * scene.grid.width + cols
    offset = (result.best_on_grid.east_m, result.best_on_grid.north_m)
    X, valid = service.cell_features(scene, scene.manifest["default_feature_set"], cells, offset)
    assert valid.all()
    learned = SufficientStats.zeros(X.shape[1]).learn(X, y)
    # the service decodes stored · float32(1/127): equal to ~1e-7
    np.testing.assert_allclose(learned.G, stats.G[0], rtol=1e-6, atol=1e-3)
    evidence = log_evidence(learned.G, learned.b, learned.yy, learned.n, ALPHA, NOISE_VAR)
    assert math.isclose(evidence, result.surface.max(), rel_tol=1e-6)


def test_every_method_finds_the_same_surface(scene, drive):
    rows, cols, _, y = drive
    pick = slice(0, None, 7)  # a seventh of the swath keeps the gather method quick
    first, *others = (run_search(scene, rows[pick], cols[pick], y[pick], m) for m in METHODS)
    for other in others:
        np.testing.assert_allclose(other.surface, first.surface, rtol=1e-11)
        assert other.best_cells == first.best_cells
        np.testing.assert_allclose(
            (other.best.east_m, other.best.north_m),
            (first.best.east_m, first.best.north_m),
            atol=1e-9,
        )


# --- the peak refinement -----------------------------------------------------------------


def test_the_refinement_finds_the_vertex_of_a_quadratic_and_stays_within_half_a_step():
    i, j = np.mgrid[0:7, 0:7].astype(np.float64)
    surface = -2.0 * (i - 3.3) ** 2 - (j - 2.8) ** 2 + 0.5 * (i - 3.3) * (j - 2.8)
    np.testing.assert_allclose(refine_peak(surface, (3, 3)), (0.3, -0.2), atol=1e-12)
    far = -((i - 3.9) ** 2) - (j - 3.0) ** 2
    np.testing.assert_allclose(refine_peak(far, (3, 3)), (0.5, 0.0), atol=1e-12)
    assert refine_peak(surface, (0, 3)) == (0.0, 0.0)  # border: the grid peak


# --- bad input -----------------------------------------------------------------------------


def test_no_examples_is_a_clear_error(scene):
    with pytest.raises(ValueError, match="no examples"):
        run_search(scene, np.array([], int), np.array([], int), np.array([]))


def test_examples_with_no_features_at_some_shift_everywhere_is_a_clear_error(scene):
    rows, cols, y = random_examples(4, (-50, -20), (0, 50), 100)  # all outside the scene
    with pytest.raises(ValueError, match="all 100 examples were dropped"):
        run_search(scene, rows, cols, y)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"method": "sparse"}, "unknown method 'sparse'"),
        ({"y": [1.0, 2.0]}, "one value per example"),
        ({"y": [1.0, math.nan, 2.0]}, "must be finite"),
        ({"rows": [0.5, 1.0, 2.0]}, "integer cell indices"),
        ({"shift_indices": [0, 0]}, "distinct"),
        ({"shift_indices": [10_000]}, "subset of"),
    ],
)
def test_bad_arguments_are_clear_errors(scene, kwargs, message):
    args = {"rows": [100, 101, 102], "cols": [100, 100, 100], "y": [3.0, 4.0, 5.0], **kwargs}
    grid = ShiftGrid.from_metres(scene.grid.resolution, 1.0)
    with pytest.raises(ValueError, match=message):
        shift_statistics(window_reader(scene), grid=grid, **args)


def test_features_that_are_not_multiples_of_the_quantum_are_refused(scene):
    grid = ShiftGrid.from_metres(scene.grid.resolution, 1.0)
    read = window_reader(scene)

    def off_grid(row0: int, col0: int, height: int, width: int) -> np.ma.MaskedArray:
        return read(row0, col0, height, width) + 0.3 / 127.0

    with pytest.raises(ValueError, match="not multiples of quantum"):
        shift_statistics(off_grid, [100], [100], [3.0], grid, quantum=FEATURE_SCALE)


def test_evidence_needs_every_shift_of_the_grid(scene):
    grid = ShiftGrid.from_metres(scene.grid.resolution, 1.0)
    part = shift_statistics(window_reader(scene), [100], [100], [3.0], grid, shift_indices=[0])
    assert isinstance(part, ShiftStats)
    with pytest.raises(ValueError, match="combine every block"):
        alignment_from_stats(grid, part, ALPHA, NOISE_VAR)
