"""The learning curve: log-scale MAE of the prior map against ground truth vs driving time.

Maps of one scene, all scored at every scoring time on the same cells — those the vehicle
has not sensed yet (and that have features): MOLL online (the mission's prior while the
vehicle drives seeded courses one after another); a hand-trained baseline — a
one-hidden-layer neural network (scikit-learn MLP) trained on labelled pixels of *other*
scenes in the same feature space, mapping features → class → cost, as the seed's
human-supervised system did; the oracle batch fit — the same linear model fitted on every
cell of this scene (the best these features allow a linear map to do), and for expanded
learners the same in their feature map; and a constant map. The references are fixed
maps, but the cells they are scored on shrink as the vehicle senses more, so each is a
curve too (scored on every cell, they are levels; both are reported).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from rasterio.windows import Window

from mollsvc.costs import LOG_COST_MAX, LOG_COST_MIN, to_log_cost
from mollsvc.learning import SufficientStats
from mollsvc.plots import png_figure
from mollsvc.service.features import feature_layer_name
from mollsvc.service.missions import Hyperparameters, MissionService
from mollsvc.sim.courses import Course
from mollsvc.sim.drive import DriveParams, drive
from mollsvc.sim.perception import Perception, Sensor
from mollsvc.sim.transport import InProcessClient
from mollsvc.sim.world import World


@dataclass
class LabelledFeatures:
    """Features (n, k) and class names (n,) of labelled pixels of one training scene."""

    X: NDArray[np.float64]
    classes: NDArray[np.str_]


@dataclass
class Curve:
    times_s: list[float] = field(default_factory=list)
    moll_mae: list[float] = field(default_factory=list)
    unsensed_cells: list[int] = field(default_factory=list)
    reference_mae: dict[str, list[float]] = field(default_factory=dict)
    """Each reference map's MAE on the same not-yet-sensed cells as `moll_mae`."""
    sensed: NDArray[np.bool_] | None = field(default=None, repr=False)


def scene_features(service: MissionService, scene: str, featureset_id: str) -> NDArray:
    """(rows, cols, k) features of a whole scene, NaN where it has none."""
    sc = service.scenes.open(scene)
    values = sc.reader(feature_layer_name(featureset_id)).read_values(
        Window(0, 0, sc.grid.width, sc.grid.height)
    )
    data = np.moveaxis(np.ma.getdata(values).astype(np.float64), 0, -1)
    data[np.ma.getmaskarray(values).any(axis=0)] = np.nan
    return data


def labelled_sample(
    features: NDArray, world: World, n: int, rng: np.random.Generator
) -> LabelledFeatures:
    """Up to n labelled pixels (features, class name) drawn uniformly from a scene."""
    ok = np.flatnonzero(np.isfinite(features).all(axis=-1).ravel())
    take = rng.choice(ok, min(n, len(ok)), replace=False)
    names = np.asarray(world.class_names)[world.classes.ravel()[take]]
    return LabelledFeatures(features.reshape(-1, features.shape[-1])[take], names)


def hand_trained_log_cost(
    training: list[LabelledFeatures],
    features: NDArray,
    class_costs: dict[str, float],
    seed: int = 0,
) -> NDArray[np.float64]:
    """ln cost (rows, cols) predicted by an MLP (one hidden layer of 32) trained on other
    scenes' labelled pixels: features → class → the class's cost."""
    from sklearn.neural_network import MLPClassifier

    X = np.concatenate([t.X for t in training])
    y = np.concatenate([t.classes for t in training])
    model = MLPClassifier(hidden_layer_sizes=(32,), max_iter=300, random_state=seed)
    model.fit(X, y)
    flat = features.reshape(-1, features.shape[-1])
    ok = np.isfinite(flat).all(axis=1)
    out = np.full(len(flat), np.nan)
    predicted = model.predict(flat[ok])
    out[ok] = to_log_cost(np.array([class_costs[c] for c in predicted]))
    return out.reshape(features.shape[:2])


def oracle_log_cost(
    features: NDArray,
    true_log_cost: NDArray,
    alpha: float,
    noise_var: float,
    fmap: Callable[[NDArray], NDArray] | None = None,
    chunk: int = 1 << 16,
) -> NDArray[np.float64]:
    """ln cost of the model fitted on every cell of the scene (posterior mean): linear in
    the features, or in `fmap(features)` (a learner's feature map). Cells are mapped and
    accumulated `chunk` at a time, so an expanded map never exists for the whole scene."""
    flat = features.reshape(-1, features.shape[-1])
    truth = true_log_cost.ravel()
    ok = np.flatnonzero(np.isfinite(flat).all(axis=1))
    mapped = (lambda rows: rows) if fmap is None else fmap
    stats = None
    for start in range(0, len(ok), chunk):
        rows = ok[start : start + chunk]
        X = mapped(flat[rows])
        stats = (stats or SufficientStats.zeros(X.shape[1])).learn(X, truth[rows])
    out = np.full(len(flat), np.nan)
    if stats is None:
        return out.reshape(features.shape[:2])
    lam = stats.G / noise_var + alpha * np.eye(stats.k)
    beta = np.linalg.solve(lam, stats.b / noise_var)
    for start in range(0, len(ok), chunk):
        rows = ok[start : start + chunk]
        out[rows] = mapped(flat[rows]) @ beta
    return out.reshape(features.shape[:2])


def log_errors(predicted: NDArray, truth: NDArray, where: NDArray[np.bool_]) -> NDArray:
    """|predicted − truth| (ln cost) on `where` cells with a prediction. Predictions are
    scored as served: clipped to the cost range of `mollsvc.costs` (a linear map can predict
    ln costs far outside it where it extrapolates; the map it serves cannot)."""
    ok = where & np.isfinite(predicted)
    served = np.clip(predicted[ok], LOG_COST_MIN, LOG_COST_MAX)
    return np.abs(served - truth[ok])


def mae(predicted: NDArray, truth: NDArray, where: NDArray[np.bool_]) -> float:
    errors = log_errors(predicted, truth, where)
    return float(errors.mean()) if errors.size else float("nan")


def moll_curve(
    service: MissionService,
    scene: str,
    world: World,
    courses: list[Course],
    *,
    every_s: float = 20.0,
    max_time_s: float = 600.0,
    params: DriveParams | None = None,
    perception: Perception | None = None,
    hyper: Hyperparameters | None = None,
    references: dict[str, NDArray] | None = None,
) -> tuple[Curve, str]:
    """MOLL's MAE on not-yet-sensed cells every `every_s` of driving, over the courses
    driven one after another by one mission (learning with `hyper`) until `max_time_s`,
    with the MAE of each reference map (name → ln cost (rows, cols)) on the same cells;
    and the mission id."""
    mission = service.create_mission(scene, hyper).id
    client = InProcessClient(service, mission)
    sensor = Sensor(world, perception or Perception())
    sensed = np.zeros(world.grid.shape, bool)
    truth = to_log_cost(world.cost)
    grid = world.grid
    references = references or {}
    curve = Curve(reference_mae={name: [] for name in references})
    offset = [0.0]

    def score(t: float) -> None:
        p = service.predict(mission, Window(0, 0, grid.width, grid.height))
        curve.times_s.append(round(t, 1))
        curve.moll_mae.append(mae(p.mu.astype(np.float64), truth, ~sensed))
        curve.unsensed_cells.append(int((~sensed).sum()))
        for name, ref in references.items():
            curve.reference_mae[name].append(mae(ref, truth, ~sensed))

    score(0.0)
    next_score = [every_s]

    def on_tick(t: float, pos) -> None:
        rows, cols, _ = sensor.cells(pos[0], pos[1])
        sensed[rows, cols] = True
        if offset[0] + t >= next_score[0]:
            score(offset[0] + t)
            next_score[0] += every_s

    base = params or DriveParams()
    for course in courses:
        left = max_time_s - offset[0]
        if left <= 0:
            break
        run_params = DriveParams(**{**base.__dict__, "max_time_s": left})
        result = drive(
            world,
            course.start,
            course.goal,
            "moll",
            client=client,
            params=run_params,
            perception=perception,
            seed=course.index,
            on_tick=on_tick,
        )
        offset[0] += result.time_s
    curve.sensed = sensed
    return curve, mission


def first_time_below(curve: Curve, reference: str) -> float | None:
    """The first scored driving time at which MOLL's MAE is below the reference map's, on
    the same cells."""
    for t, m, r in zip(curve.times_s, curve.moll_mae, curve.reference_mae[reference], strict=True):
        if m < r:
            return t
    return None


REFERENCE_STYLES = {
    "hand_trained": ("C1", "--", "hand-trained MLP"),
    "oracle": ("C2", ":", "oracle batch fit (linear)"),
    "oracle_learner": ("C3", ":", "oracle batch fit ({learner})"),
    "constant": ("0.5", "-.", "constant map"),
}
"""Plot colour, line style and label of each reference map."""


def plot_curve(report: dict, path) -> None:
    """MOLL's curves and every reference's, all on the same unsensed cells (the references
    from `report["unsensed_mae"]`, drawn for the main learner's cells)."""
    with png_figure(path, (6.4, 4.2)) as (_fig, ax):
        minutes = np.asarray(report["times_s"]) / 60.0
        ax.plot(minutes, report["moll_mae"], "-o", ms=3, label=f"MOLL online ({report['learner']})")
        if "moll_seed_mae" in report:
            ax.plot(
                minutes, report["moll_seed_mae"], "-o", ms=3, color="C4", label="MOLL online (seed)"
            )
        for name, values in report["unsensed_mae"].items():
            colour, style, label = REFERENCE_STYLES[name]
            lw = 1 if name == "constant" else 1.5
            ax.plot(minutes, values, color=colour, ls=style, lw=lw, label=label.format(**report))
        ax.set_xlabel("driving time (min)")
        ax.set_ylabel("log-scale MAE on unsensed cells (ln cost)")
        ax.set_title(f"learning curve — {report['scene']}", fontsize=10)
        ax.legend(fontsize=8)
