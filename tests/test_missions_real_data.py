"""MOLL on real labelled imagery: a simulated vehicle drives across a Dubai image the mission
has never seen, reports perception costs derived from the human labels, and the service
learns to predict cost on the cells it never sensed.

Scene: Dubai tile 1, image_part_008 (797×644 px, pixel size assumed 0.5 m, assigned grid):
open construction land, a highway with frontage roads and planted strips, an industrial
block of buildings, and a lagoon. Its feature set is fitted on the image alone (no labels).

Perception (simulated): the mask's class gives the true cost — road 16, land (unpaved) 32,
vegetation 10000, building 65535, water 65535; unlabeled pixels (0.2 %) are skipped (the
simulated perception reports nothing there). A report is the true cost times log-normal
noise, σ = 0.1 + 0.05·range (ln cost; 0.1 at the vehicle, 0.7 at 12 m, 0.85 at 15 m).

Drive: a polyline over land, past the roundabout and planted strips, along the highway and
down a street between the buildings; the lagoon is never approached. Every 2 m the vehicle
reports every labelled cell within 15 m with its range; the mission ignores those beyond
12 m. "Never sensed" = no example in the ledger after the whole drive.

Printed (pytest -s): log-scale MAE on never-sensed cells next to the best constant map
(the median of the learned examples), ROC-AUC of predicted cost for lethal (building,
water) vs drivable (road, land) cells, both after 10 % of the drive and after all of it,
and the mean xᵀVx = σ_p² − σ_l² on the sensed cells and on the never-sensed lagoon.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest
from missions_helpers import Grid, dubai_image, ingest_dubai
from PIL import Image
from rasterio.windows import Window
from sklearn.metrics import roc_auc_score

from mollsvc.features import FeatureParams
from mollsvc.service.missions import Hyperparameters, MissionService, SampleBatch
from mollsvc.store import MissionStore
from tiles.store import SceneStore

CLASSES = ("Unlabeled", "Road", "Land (unpaved)", "Vegetation", "Building", "Water")
ROAD, LAND, VEGETATION, BUILDING, WATER = range(1, 6)
TRUE_COST = {ROAD: 16.0, LAND: 32.0, VEGETATION: 10000.0, BUILDING: 65535.0, WATER: 65535.0}
LETHAL, DRIVABLE = (BUILDING, WATER), (ROAD, LAND)

HYPER = Hyperparameters(
    alpha=0.05,
    sigma_l=0.9,
    sigma_g=0.4,
    max_range_m=12.0,
    range_bucket_m=1.0,
    confidence_sigma=1.2,
)
SENSOR_RANGE_M = 15.0
TICK_M = 2.0
# (col, row) pixels of the image: land → roundabout → planted strips → highway → street
PATH_PX = [(740, 120), (520, 190), (360, 260), (300, 360), (330, 440), (570, 405), (580, 470)]
PATH_PX += [(575, 630)]


def noise_sigma(range_m: np.ndarray) -> np.ndarray:
    return 0.1 + 0.05 * range_m


def decode_mask(path, legend_path) -> np.ndarray:
    """Class index per pixel (rows, cols) from an RGB-coded mask; palette PNGs are resolved
    through their palette. (0, 0, 0) is unlabeled."""
    legend = json.loads(legend_path.read_text())["mask_rgb_to_class"]
    with Image.open(path) as im:
        rgb = np.asarray(im.convert("RGB")).astype(np.int64)
    code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
    labels = np.full(code.shape, -1, np.int64)
    labels[code == 0] = 0
    for colour, name in legend.items():
        r, g, b = (int(v) for v in colour.strip("()").split(","))
        labels[code == (r << 16 | g << 8 | b)] = CLASSES.index(name)
    assert (labels >= 0).all(), "every mask colour is in the legend"
    return labels


def drive(grid: Grid, labels: np.ndarray, seed: int) -> tuple[list[SampleBatch], np.ndarray]:
    """One batch per tick along the path, and the vehicle positions (ticks, 2) in metres."""
    px = np.array(PATH_PX, np.float64)
    wx, wy = grid.left + px[:, 0] * grid.res, grid.top - px[:, 1] * grid.res
    along = np.r_[0.0, np.cumsum(np.hypot(np.diff(wx), np.diff(wy)))]
    s = np.arange(0.0, along[-1], TICK_M)
    vx, vy = np.interp(s, along, wx), np.interp(s, along, wy)
    true_cost = np.array([np.nan] + [TRUE_COST[k] for k in range(1, 6)])[labels]
    rng = np.random.default_rng(seed)
    reach = int(SENSOR_RANGE_M / grid.res) + 1
    batches = []
    for i, (x, y) in enumerate(zip(vx, vy, strict=True)):
        r0, c0 = int((grid.top - y) / grid.res), int((x - grid.left) / grid.res)
        rows, cols = np.mgrid[r0 - reach : r0 + reach + 1, c0 - reach : c0 + reach + 1]
        rows, cols = rows.ravel(), cols.ravel()
        inside = (rows >= 0) & (rows < grid.height) & (cols >= 0) & (cols < grid.width)
        rows, cols = rows[inside], cols[inside]
        cx, cy = grid.centre(rows, cols)
        range_m = np.hypot(cx - x, cy - y)
        seen = (range_m <= SENSOR_RANGE_M) & (labels[rows, cols] > 0)
        rows, cols, cx, cy, range_m = rows[seen], cols[seen], cx[seen], cy[seen], range_m[seen]
        noise = np.exp(noise_sigma(range_m) * rng.standard_normal(len(rows)))
        cost = true_cost[rows, cols] * noise
        batches.append(SampleBatch(f"tick-{i:04d}", cx, cy, cost, range_m))
    return batches, np.stack([vx, vy], axis=1)


@dataclass
class Scores:
    mae: float
    mae_constant: float
    auc: float
    mean_log_cost: dict[str, float]


@dataclass
class Drive:
    grid: Grid
    labels: np.ndarray
    batches: list[SampleBatch]
    results: list
    sensed: np.ndarray
    never_sensed: np.ndarray
    early: Scores
    full: Scores
    novelty_sensed: float
    novelty_lagoon: float
    service: MissionService
    mission: str


def score(pred, labels, never_sensed, constant: float) -> Scores:
    cells = never_sensed & np.isfinite(pred.cost)
    truth = np.log(np.array([np.nan] + [TRUE_COST[k] for k in range(1, 6)])[labels[cells]])
    predicted = np.log(pred.cost[cells].astype(np.float64))
    lab = labels[cells]
    pair = np.isin(lab, LETHAL + DRIVABLE)
    return Scores(
        mae=float(np.abs(predicted - truth).mean()),
        mae_constant=float(np.abs(constant - truth).mean()),
        auc=float(roc_auc_score(np.isin(lab[pair], LETHAL), predicted[pair])),
        mean_log_cost={CLASSES[k]: float(predicted[lab == k].mean()) for k in range(1, 6)},
    )


@pytest.fixture(scope="module")
def run(shared_data, tmp_path_factory) -> Drive:
    data_dir = tmp_path_factory.mktemp("real-drive")
    image = dubai_image(shared_data, 1, 8)
    mask = shared_data / "dubai" / "tile_1" / "masks" / "image_part_008.png"
    scene = ingest_dubai(
        data_dir,
        "dubai-t1-8",
        image,
        (320000.0, 2770000.0),
        params=FeatureParams(mixture_samples=8000, seed=5),
    )
    grid = Grid.of(scene)
    labels = decode_mask(mask, shared_data / "dubai" / "legend.json")
    assert labels.shape == (grid.height, grid.width)
    service = MissionService(SceneStore(data_dir), MissionStore(f"sqlite:///{data_dir / 'm.db'}"))
    mission = service.create_mission(scene.name, HYPER).id
    batches, _ = drive(grid, labels, seed=17)
    whole = Window(0, 0, grid.width, grid.height)

    tenth = len(batches) // 10
    results = [service.ingest(mission, b) for b in batches[:tenth]]
    early_pred = service.predict(mission, whole)
    results += [service.ingest(mission, b) for b in batches[tenth:]]
    full_pred = service.predict(mission, whole)

    rows = service.missions.all_rows(mission)
    sensed = np.zeros(labels.shape, bool)
    sensed.flat[rows.cells] = True
    never_sensed = ~sensed & (labels > 0)
    constant = float(np.median(rows.y))
    early = score(early_pred, labels, never_sensed, constant)
    full = score(full_pred, labels, never_sensed, constant)
    var_l = HYPER.sigma_l**2
    xvx = full_pred.sigma.astype(np.float64) ** 2 - var_l
    lagoon = never_sensed & (labels == WATER)
    out = Drive(
        grid,
        labels,
        batches,
        results,
        sensed,
        never_sensed,
        early,
        full,
        float(xvx[sensed].mean()),
        float(xvx[lagoon].mean()),
        service,
        mission,
    )
    n_samples = sum(len(b.x) for b in batches)
    sensed_classes = {CLASSES[k]: int((labels[sensed] == k).sum()) for k in range(1, 6)}
    print(
        f"\nreal-data drive: {len(batches)} ticks, {n_samples} samples, {sensed.sum()} cells "
        f"sensed {sensed_classes}, {never_sensed.sum()} labelled cells never sensed"
    )
    for name, s in (("after 10% of the path", early), ("after the whole path", full)):
        print(
            f"  {name}: log-scale MAE {s.mae:.3f} (best constant map {s.mae_constant:.3f}), "
            f"ROC-AUC lethal vs drivable {s.auc:.3f}"
        )
        print(
            "    mean predicted ln cost by class: "
            + ", ".join(f"{k} {v:.2f}" for k, v in s.mean_log_cost.items())
        )
    print(
        f"  mean xᵀVx = σ_p² − σ_l²: sensed cells {out.novelty_sensed:.2e}, never-sensed "
        f"lagoon (water) {out.novelty_lagoon:.2e}"
    )
    return out


def test_the_lagoon_is_never_sensed_and_every_other_class_is(run):
    sensed = run.labels[run.sensed]
    assert not (sensed == WATER).any()
    for k in (ROAD, LAND, VEGETATION, BUILDING):
        assert (sensed == k).sum() > 500, CLASSES[k]


def test_only_estimates_within_max_range_become_examples(run):
    """The ledger holds exactly the cells with a usable estimate within 12 m; farther
    estimates and garbage costs (> 1e6) are counted, never learned."""
    usable = np.zeros(run.labels.shape, bool)
    beyond = garbage = 0
    for b in run.batches:
        good = b.cost <= 1e6
        near = b.range_m <= HYPER.max_range_m
        garbage += int((~good).sum())
        beyond += int((good & ~near).sum())
        rows = np.floor((run.grid.top - b.y[good & near]) / run.grid.res).astype(int)
        cols = np.floor((b.x[good & near] - run.grid.left) / run.grid.res).astype(int)
        usable[rows, cols] = True
    np.testing.assert_array_equal(run.sensed, usable)
    assert sum(r.ignored_range for r in run.results) == beyond > 100_000
    assert sum(r.rejected["bad_cost"] for r in run.results) == garbage
    assert sum(r.rejected["outside_scene"] + r.rejected["non_finite"] for r in run.results) == 0


def test_learned_cost_separates_lethal_from_drivable_cells_never_sensed(run):
    assert run.full.auc >= 0.75


def test_the_learned_map_beats_the_best_constant_map_on_cells_never_sensed(run):
    assert run.full.mae < run.full.mae_constant


def test_predictions_improve_as_more_of_the_path_is_learned(run):
    assert run.full.mae < run.early.mae
    assert run.full.auc > run.early.auc


def test_sigma_is_larger_on_a_class_never_sensed_than_on_the_training_cells(run):
    """The lagoon looks like nothing the vehicle drove past: xᵀVx there is far larger."""
    assert run.novelty_lagoon > 100 * run.novelty_sensed
    pred = run.service.predict(run.mission, Window(0, 0, run.grid.width, run.grid.height))
    confident = pred.confident
    assert confident[run.sensed].mean() > 0.99
    assert confident[run.never_sensed & (run.labels == WATER)].mean() < 0.5


def test_a_fresh_service_verifies_the_statistics_of_the_whole_drive(run):
    data_dir = run.service.scenes.data_dir
    fresh = MissionService(SceneStore(data_dir), MissionStore(run.service.missions.url))
    assert fresh.verify(run.mission)
    assert math.isclose(fresh.missions.get(run.mission).stats.n, run.sensed.sum())
