"""Mission service: create and open missions, ingest sample batches, predict, select features.

Frames: samples arrive as (x, y) in a given CRS (default the scene's); they map to scene
cells (row, col) on the scene grid. The ledger is kept in that vehicle frame; the mission's
alignment offset (east, north metres) says where on the imagery a cell's features are read:
features of cell (r, c) come from (r + Δr, c + Δc), `shift_cells(offset)`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from rasterio.windows import Window

from mollsvc.costs import (
    COST_MAX,
    COST_MIN,
    LOG_COST_MAX,
    LOG_COST_MIN,
    LOG_COST_THRESHOLDS,
    from_log_cost,
    to_log_cost,
    valid_cost_mask,
)
from mollsvc.errors import IncompatibleFeatureSet, InvalidParameters, InvalidSamples
from mollsvc.features import FeatureSet
from mollsvc.features.featureset import CONSTANT_BAND
from mollsvc.learning import (
    LEARNERS,
    POINT_ESTIMATES,
    ARDResult,
    BayesianLinearModel,
    FeatureMap,
    GroupNoise,
    Posterior,
    SufficientStats,
    ard,
    correlated_example_weight,
)
from mollsvc.ledger import CellExamples, LedgerPolicy, merge
from mollsvc.precedence import Precedence
from mollsvc.service.features import feature_layer_name
from mollsvc.service.scenes import FeatureSetRegistry
from mollsvc.store import MissionRecord, MissionStore, MissionTransaction
from tiles.cache import DEFAULT_CACHE_BYTES, BlockCache
from tiles.grid import transform_xy
from tiles.reader import RasterReader
from tiles.store import Scene, SceneStore

log = logging.getLogger(__name__)

MAX_BATCH_SAMPLES = 100_000
STATS_RTOL = 1e-9
# how long a mission record read from the store is trusted without checking its stamp
# (seconds): bounds how late this process sees changes made by other processes
RECORD_TTL_S = 1.0
# sample batches prepared (checked, mapped to cells, features read) at once by one service
PREPARE_SLOTS = 2
# largest accepted σ_l or σ_g (ln cost): far beyond any real noise, and σ² stays finite
MAX_SIGMA = 1e3


@dataclass(frozen=True)
class Hyperparameters:
    """A mission's learning settings (ln-cost units unless stated).

    alpha: prior precision of each weight (scalar: isotropic; list: one per feature);
    sigma_l: model noise σ_l; sigma_g: perception label noise σ_g;
    max_range_m / range_bucket_m: the ledger policy (metres);
    confidence_sigma: predictions with σ_p below this are confident;
    features: the names of the feature-set bands the model uses (None: all of them);
    learner: what its weights multiply, one of `mollsvc.learning.LEARNERS` ("seed": the
    bands themselves; "experts": one linear model per mixture component; "pooled": a shared
    linear model plus a deviation per component);
    component_noise: with the experts learner, each component's σ_l is fitted to its own
    examples (`mollsvc.learning.blr.GroupNoise`), sigma_l being the prior's mode and
    noise_prior_n (examples) its weight (noise_prior_sigma_l, if set, is the mode instead
    of sigma_l), so a component whose labels its features do not
    explain predicts with a wide σ_p instead of a confident mean; the other learners (and an
    experts model without the constant band) have the one sigma_l;
    correlation_m: the distance (m) over which neighbouring cells' labels are correlated —
    the cells of a correlation_m square count as one independent example
    (`mollsvc.learning.correlated_example_weight` of the scene's cell size), so that a
    patch of a few hundred similar cells near the vehicle does not make the model
    confident; 0 (the default, as first proposed): every cell is independent;
    prior_cost: the cost (distance ratio, within the cost range) the model predicts for a
    cell before it has learned anything — the prior mean of the constant weights is
    ln(prior_cost) (`mollsvc.learning.FeatureMap.constant_weights`; needs the constant band),
    so an untrained map reads this cost rather than the cheapest; None (the default, as
    first proposed): a prior mean of 0, which predicts ln cost 0 (clipped to the cheapest
    cost) until examples say otherwise;
    point_estimate: the cost a prediction serves — "mean" (the posterior mean of ln cost, as
    first proposed) or "median": the median of the distribution given by regressions of
    1[ln cost ≤ t] at `mollsvc.costs.LOG_COST_THRESHOLDS` sharing the model's Gram matrix
    (`mollsvc.learning.BayesianLinearModel(point=…)`); where costs sit at a few levels (a
    roof, a canopy) the mean falls between them and the median picks one. σ_p (and so
    the confidence) is the same for both.
    """

    alpha: float | list[float] = 0.1
    sigma_l: float = 0.7
    sigma_g: float = 0.5
    max_range_m: float = 12.0
    range_bucket_m: float = 0.5
    confidence_sigma: float = 1.0
    features: list[str] | None = None
    learner: str = "seed"
    component_noise: bool = True
    noise_prior_n: float = 20.0
    noise_prior_sigma_l: float | None = None
    correlation_m: float = 0.0
    prior_cost: float | None = None
    point_estimate: str = "mean"

    def __post_init__(self) -> None:
        alphas = np.atleast_1d(np.asarray(self.alpha, np.float64))
        checks = {
            "alpha": bool(np.all(np.isfinite(alphas) & (alphas > 0))),
            "sigma_l": 0 <= self.sigma_l <= MAX_SIGMA,
            "sigma_g": 0 <= self.sigma_g <= MAX_SIGMA,
            "max_range_m": math.isfinite(self.max_range_m) and self.max_range_m > 0,
            "range_bucket_m": math.isfinite(self.range_bucket_m) and self.range_bucket_m > 0,
            "confidence_sigma": self.confidence_sigma > 0,
            "learner": self.learner in LEARNERS,
            "noise_prior_n": math.isfinite(self.noise_prior_n) and self.noise_prior_n >= 0,
            "noise_prior_sigma_l": self.noise_prior_sigma_l is None
            or 0 <= self.noise_prior_sigma_l <= MAX_SIGMA,
            "correlation_m": math.isfinite(self.correlation_m) and self.correlation_m >= 0,
            "prior_cost": self.prior_cost is None or COST_MIN <= self.prior_cost <= COST_MAX,
            "point_estimate": self.point_estimate in POINT_ESTIMATES,
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            raise InvalidParameters(
                f"invalid {', '.join(bad)}: alpha must be > 0, sigma_l and sigma_g in "
                f"[0, {MAX_SIGMA:g}] (not both 0), max_range_m, range_bucket_m and "
                f"confidence_sigma > 0, learner one of {', '.join(LEARNERS)}, "
                f"noise_prior_n finite and >= 0, noise_prior_sigma_l in [0, {MAX_SIGMA:g}], "
                f"correlation_m finite and >= 0, prior_cost in [{COST_MIN:g}, {COST_MAX:g}], "
                f"point_estimate one of {', '.join(POINT_ESTIMATES)}"
            )
        if self.sigma_l == 0 and self.sigma_g == 0:
            raise InvalidParameters("sigma_l and sigma_g cannot both be 0")

    @property
    def policy(self) -> LedgerPolicy:
        return LedgerPolicy(self.max_range_m, self.range_bucket_m)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Hyperparameters:
        return cls(**d)


@dataclass
class SampleBatch:
    """Perception estimates: x, y (n,) in `crs` (default the scene's), cost (n,) distance
    ratio, range_m (n,) metres from the vehicle. `batch_id` makes retries idempotent."""

    batch_id: str
    x: np.ndarray
    y: np.ndarray
    cost: np.ndarray
    range_m: np.ndarray
    crs: str | None = None
    vehicle: tuple[float, float] | None = None

    @classmethod
    def from_rows(
        cls,
        batch_id: str,
        rows: object,
        crs: str | None = None,
        vehicle: tuple[float, float] | None = None,
    ) -> SampleBatch:
        """From rows [[x, y, cost, range_m], …]; `vehicle` (x, y) in the same CRS."""
        try:
            arr = np.asarray(rows, np.float64).reshape(-1, 4)
        except (ValueError, TypeError):
            raise InvalidSamples(
                "samples must be rows of 4 numbers [x, y, cost, range_m]"
            ) from None
        return cls(batch_id, arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], crs, vehicle)


@dataclass
class IngestResult:
    """Counts of one batch. accepted = learned or averaged or ignored as farther than the
    cell's best; ignored_range = beyond max range; rejected: by reason, never learned."""

    batch_id: str
    duplicate: bool
    received: int
    accepted: int
    ignored_range: int
    rejected: dict[str, int]
    new_cells: int
    replaced: int
    averaged: int
    ignored_farther: int
    model_version: int
    n_examples: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PreparedBatch:
    """A batch checked, mapped to cells and with its features read: `apply` runs it in
    the mission's transaction and returns its counts and the mission as saved."""

    mission_id: str
    apply: Callable[[MissionTransaction], tuple[IngestResult, MissionRecord]]


@dataclass
class Prediction:
    """Prior cost on a window of the scene grid: cost (rows, cols) float32 distance ratio
    (NaN where no features), sigma (rows, cols) float32 σ_p in ln cost, confident bool,
    mu (rows, cols) float32 the predicted ln cost."""

    window: Window
    cost: np.ndarray
    sigma: np.ndarray
    confident: np.ndarray
    model_version: int
    mu: np.ndarray


def shift_cells(offset_x: float, offset_y: float, resolution: float) -> tuple[int, int]:
    """(Δrow, Δcol) of imagery cells for an offset (east, north metres): the cell whose
    centre is nearest to the cell centre plus the offset."""
    return math.floor(0.5 - offset_y / resolution), math.floor(0.5 + offset_x / resolution)


class MissionService:
    """Missions over the scenes of one data directory."""

    def __init__(
        self, scenes: SceneStore, missions: MissionStore, prepare_slots: int = PREPARE_SLOTS
    ) -> None:
        self.scenes = scenes
        self.missions = missions
        self.featuresets = FeatureSetRegistry(scenes.data_dir)
        self._models: dict[str, tuple[int, BayesianLinearModel]] = {}
        # the last record read of each mission and when it was checked against the store
        self._records: dict[str, tuple[MissionRecord, float]] = {}
        self._verified: set[str] = set()
        self._lock = threading.Lock()
        # preparing a batch holds the GIL almost throughout: more batches prepared at once
        # only add threads contending with those that serve patches, not throughput
        self._prepare_slots = threading.BoundedSemaphore(prepare_slots)
        # patches are urgent; sample batches pause for them between their steps
        self.precedence = Precedence()

    @classmethod
    def open(
        cls,
        data_dir: str | Path,
        database_url: str | None = None,
        cache_bytes: int = DEFAULT_CACHE_BYTES,
    ) -> MissionService:
        scenes = SceneStore(data_dir, BlockCache(cache_bytes))
        return cls(scenes, MissionStore.for_data_dir(data_dir, database_url))

    # --- missions -------------------------------------------------------------------------

    def create_mission(
        self,
        scene: str,
        hyper: Hyperparameters | None = None,
        featureset_id: str | None = None,
    ) -> MissionRecord:
        """A new mission on `scene` with its default (or the given) feature set."""
        hyper = hyper or Hyperparameters()
        sc = self.scenes.open(scene)
        fs_id = featureset_id or sc.manifest.get("default_feature_set")
        if fs_id is None or feature_layer_name(fs_id) not in sc.layers:
            raise IncompatibleFeatureSet(
                f"scene {scene!r} has no feature stack for {fs_id or 'any feature set'}; "
                f"available: {', '.join(self._scene_featuresets(sc)) or 'none'}"
            )
        names = self.featuresets.load(fs_id).names
        if hyper.features is not None:
            unknown = sorted(set(hyper.features) - set(names))
            if unknown or not hyper.features or len(set(hyper.features)) != len(hyper.features):
                raise InvalidParameters(
                    f"features must be distinct names of the feature set; unknown: "
                    f"{', '.join(unknown) or 'none'}; available: {', '.join(names)}"
                )
        try:
            fmap = _feature_map(names, hyper)
        except ValueError as exc:
            raise InvalidParameters(str(exc)) from None
        k = fmap.dim
        if hyper.prior_cost is not None and not fmap.constant_weights().size:
            raise InvalidParameters(
                "prior_cost needs the constant band among the features the model uses"
            )
        alpha = hyper.alpha
        if isinstance(alpha, list) and len(alpha) != k:
            raise InvalidParameters(f"alpha has {len(alpha)} values; the feature set has {k}")
        record = MissionRecord(
            id=f"m{uuid.uuid4().hex[:12]}",
            scene=scene,
            featureset_id=fs_id,
            params=hyper.to_dict(),
            stats=SufficientStats.zeros(
                k, LOG_COST_THRESHOLDS if hyper.point_estimate == "median" else None
            ),
        )
        self.missions.create(record)
        self._verified.add(record.id)
        return record

    def mission(self, mission_id: str) -> MissionRecord:
        """The mission; the first time in this process its statistics are checked against
        a rebuild from the ledger (and replaced by it, with a warning, if they differ)."""
        if mission_id not in self._verified:
            self.verify(mission_id)
        record = self.cached_mission(mission_id)
        if record is not None:
            return record
        with self._lock:
            cached = self._records.get(mission_id)
        stamp = self.missions.stamp(mission_id)
        if cached is None or (cached[0].version, cached[0].updated_at) != stamp:
            cached = (self.missions.get(mission_id), 0.0)
        with self._lock:
            self._records[mission_id] = (cached[0], time.monotonic())
        return cached[0]

    def cached_mission(self, mission_id: str) -> MissionRecord | None:
        """The mission as read (or checked) less than RECORD_TTL_S ago, without a store query;
        None otherwise. Changes made through this service are seen at once (they drop the
        record); changes by other processes within RECORD_TTL_S."""
        with self._lock:
            cached = self._records.get(mission_id)
        if cached is not None and time.monotonic() - cached[1] < RECORD_TTL_S:
            return cached[0]
        return None

    def _forget(self, mission_id: str) -> None:
        with self._lock:
            self._records.pop(mission_id, None)

    def _remember(self, record: MissionRecord) -> None:
        """Take a record this service has just committed as current."""
        with self._lock:
            self._records[record.id] = (record, time.monotonic())

    def hyper(self, record: MissionRecord) -> Hyperparameters:
        return Hyperparameters.from_dict(record.params)

    def featureset(self, record: MissionRecord) -> FeatureSet:
        return self.featuresets.load(record.featureset_id)

    def feature_names(self, record: MissionRecord) -> list[str]:
        """The names of the mission's weights, in order."""
        return self.feature_map(record).weight_names

    def feature_map(self, record: MissionRecord) -> FeatureMap:
        """Stack rows → what the mission's weights multiply."""
        return _feature_map(self.featureset(record).names, self.hyper(record))

    def _scene_featuresets(self, scene: Scene) -> list[str]:
        return [ly.source for ly in scene.layers.values() if ly.kind == "features" and ly.source]

    # --- features of cells ----------------------------------------------------------------

    def cell_features(
        self,
        scene: Scene,
        featureset_id: str,
        cells: np.ndarray,
        offset: tuple[float, float],
        fmap: FeatureMap | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Features (m, k) float64 of vehicle-frame cells under `offset` (mapped by `fmap`,
        if given), and validity (m,)."""
        reader = scene.reader(feature_layer_name(featureset_id))
        rows, cols = np.divmod(np.asarray(cells, np.int64), scene.grid.width)
        d_row, d_col = shift_cells(*offset, scene.grid.resolution)
        values = reader.gather(rows + d_row, cols + d_col)
        valid = ~np.ma.getmaskarray(values).any(axis=1)
        X = np.ma.getdata(values).astype(np.float64)
        return (X if fmap is None else fmap(X)), valid

    def rebuild_stats(
        self,
        record: MissionRecord,
        rows: CellExamples,
        offset: tuple[float, float] | None = None,
    ) -> SufficientStats:
        """Statistics recomputed from ledger rows (all of the mission's, in cell order)
        under the mission's offset (or `offset`); cells with no features there are left
        out (their rows stay in the ledger)."""
        stats = SufficientStats.zeros(record.stats.k, record.stats.thresholds)
        if len(rows):
            scene = self.scenes.open(record.scene)
            X, valid = self.cell_features(
                scene,
                record.featureset_id,
                rows.cells,
                offset or (record.offset_x, record.offset_y),
                self.feature_map(record),
            )
            if valid.any():
                stats.learn(X[valid], rows.y[valid])
        return stats

    def apply_offset(self, mission_id: str, offset_x: float, offset_y: float) -> dict:
        """Set the mission's alignment offset (east, north metres) and relearn its whole
        ledger under it in one transaction (a new model version). Returns the summary."""
        for name, v in (("offset_x", offset_x), ("offset_y", offset_y)):
            if not math.isfinite(v) or abs(v) > 1000:
                raise InvalidParameters(f"{name} must be a finite offset within ±1000 m")
        with self.missions.transaction(mission_id) as txn:
            record = txn.record
            stats = self.rebuild_stats(record, txn.all_rows(), (offset_x, offset_y))
            txn.save(
                record.evolve(
                    stats=stats, offset_x=offset_x, offset_y=offset_y, version=record.version + 1
                )
            )
        self._forget(mission_id)
        return self.summary(mission_id)

    def verify(self, mission_id: str) -> bool:
        """True if the stored statistics equal a rebuild from the ledger; else fix them."""
        with self.missions.transaction(mission_id) as txn:
            record = txn.record
            rebuilt = self.rebuild_stats(record, txn.all_rows())
            same = _stats_close(record.stats, rebuilt)
            if not same:
                if np.isnan(record.stats.q).all():  # saved before q existed: complete them
                    log.info("mission %s: statistics completed from the ledger", mission_id)
                else:
                    log.warning(
                        "mission %s: stored statistics differ from the ledger; rebuilt them",
                        mission_id,
                    )
                txn.save(record.evolve(stats=rebuilt, version=record.version + 1))
        self._verified.add(mission_id)
        self._forget(mission_id)
        return same

    # --- ingest ---------------------------------------------------------------------------

    def ingest(
        self, mission_id: str, batch: SampleBatch | Callable[[], SampleBatch]
    ) -> IngestResult:
        """Apply a batch in one transaction (shared with batches other threads send at the
        same time: `MissionStore.apply`), returning once it is committed; a batch id seen
        before changes nothing and returns the counts it had (with `duplicate` set).

        `batch` may be a function that parses it: it is then called in the preparing slot,
        as parsing holds the GIL too. Preparing (checks, cells, features; no writes) takes
        one of `PREPARE_SLOTS` slots once no urgent work runs, and pauses for urgent work
        between its steps; the commit waits for its group outside the slot.
        """
        with self._prepare_slots:
            self.precedence.pause_for_urgent()
            prepared = self._prepare_ingest(mission_id, batch() if callable(batch) else batch)
        result, saved = self.missions.apply(prepared.mission_id, prepared.apply)
        self._remember(saved)
        return result

    def _prepare_ingest(self, mission_id: str, batch: SampleBatch) -> PreparedBatch:
        """Check a batch, map it to scene cells and read their features (no writes)."""
        if not batch.batch_id or len(batch.batch_id) > 128:
            raise InvalidSamples("batch_id must be a non-empty string of at most 128 characters")
        n = len(batch.x)
        if not (len(batch.y) == len(batch.cost) == len(batch.range_m) == n):
            raise InvalidSamples("x, y, cost and range_m must have the same length")
        if n > MAX_BATCH_SAMPLES:
            raise InvalidSamples(f"{n} samples in one batch; at most {MAX_BATCH_SAMPLES}")
        record = self.mission(mission_id)
        scene = self.scenes.open(record.scene)
        hyper = self.hyper(record)
        policy = hyper.policy
        grid = scene.grid
        finite = (
            np.isfinite(batch.x)
            & np.isfinite(batch.y)
            & np.isfinite(batch.range_m)
            & (batch.range_m >= 0)
        )
        good_cost = valid_cost_mask(batch.cost)
        x, y = transform_xy(
            np.where(finite, batch.x, 0.0),
            np.where(finite, batch.y, 0.0),
            batch.crs or grid.crs,
            grid.crs,
        )
        rows, cols = grid.xy_to_rowcol(x, y)
        inside = grid.contains(rows, cols) & finite
        vehicle = None
        if batch.vehicle is not None and all(map(math.isfinite, batch.vehicle)):
            vx, vy = transform_xy(
                np.array([batch.vehicle[0]]),
                np.array([batch.vehicle[1]]),
                batch.crs or grid.crs,
                grid.crs,
            )
            vehicle = (float(vx[0]), float(vy[0]))
        in_range = batch.range_m <= policy.max_range_m
        usable = finite & good_cost & inside & in_range
        cells = rows[usable] * grid.width + cols[usable]
        rejected = {
            "non_finite": int((~finite).sum()),
            "bad_cost": int((finite & ~good_cost).sum()),
            "outside_scene": int((finite & good_cost & ~inside).sum()),
        }
        ignored_range = int((finite & good_cost & inside & ~in_range).sum())
        log_cost = to_log_cost(batch.cost[usable])
        buckets = policy.bucket(batch.range_m[usable])
        # features are read before the write transaction (off the writer's critical path),
        # and again inside it only if the mission's offset changed meanwhile
        self.precedence.pause_for_urgent()
        features = self._batch_features(scene, record, cells)

        def apply(txn: MissionTransaction) -> tuple[IngestResult, MissionRecord]:
            self.precedence.pause_for_urgent()
            previous = txn.applied_batch(batch.batch_id)
            if previous is not None:
                return IngestResult(**{**previous, "duplicate": True}), txn.record
            current = txn.record
            X, has_features = (
                features
                if _same_features(current, record)
                else self._batch_features(scene, current, cells)
            )
            # cells whose imagery (under the offset) has no features cannot be learned
            skipped = dict(rejected)
            skipped["outside_scene"] += int((~has_features).sum())
            kept, y, kept_buckets = (
                cells[has_features],
                log_cost[has_features],
                buckets[has_features],
            )
            X = X[has_features]
            update = merge(txn.ledger_rows(kept), kept, kept_buckets, y)
            stats = current.stats.copy()
            if len(update.unlearn):
                stats.unlearn(_rows_features(kept, X, update.unlearn), update.unlearn.y)
            if len(update.learn):
                stats.learn(_rows_features(kept, X, update.learn), update.learn.y)
            changed = len(update.learn) > 0
            version = current.version + 1 if changed else current.version
            self.precedence.pause_for_urgent()
            txn.write_rows(update.learn)
            result = IngestResult(
                batch_id=batch.batch_id,
                duplicate=False,
                received=n,
                accepted=len(kept),
                ignored_range=ignored_range,
                rejected=skipped,
                new_cells=update.new_cells,
                replaced=update.replaced,
                averaged=update.averaged,
                ignored_farther=update.ignored_farther,
                model_version=version,
                n_examples=round(stats.n),
            )
            txn.record_batch(batch.batch_id, version, result.to_dict(), vehicle)
            txn.save(
                current.evolve(
                    stats=stats,
                    version=version,
                    n_batches=current.n_batches + 1,
                    n_samples=current.n_samples + n,
                )
            )
            return result, txn.record

        return PreparedBatch(mission_id, apply)

    def _batch_features(
        self, scene: Scene, record: MissionRecord, cells: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """What the weights multiply (m, dim) and validity (m,) of vehicle-frame cells under
        the mission's offset."""
        return self.cell_features(
            scene,
            record.featureset_id,
            cells,
            (record.offset_x, record.offset_y),
            self.feature_map(record),
        )

    # --- prediction -----------------------------------------------------------------------

    def model(self, record: MissionRecord) -> BayesianLinearModel:
        """The mission's learner at its stored version (cached per version)."""
        with self._lock:
            cached = self._models.get(record.id)
            if cached is not None and cached[0] == record.version:
                return cached[1]
        hyper = self.hyper(record)
        fmap = self.feature_map(record)
        groups = fmap.noise_groups() if hyper.component_noise else None
        model = BayesianLinearModel(
            record.stats.k,
            alpha=np.asarray(hyper.alpha) if isinstance(hyper.alpha, list) else hyper.alpha,
            sigma_l=hyper.sigma_l,
            sigma_g=hyper.sigma_g,
            stats=record.stats,
            group_noise=None
            if groups is None
            else GroupNoise(*groups, hyper.noise_prior_n, hyper.noise_prior_sigma_l),
            example_weight=correlated_example_weight(
                self.scenes.open(record.scene).grid.resolution, hyper.correlation_m
            ),
            prior_mean=0.0 if hyper.prior_cost is None else float(to_log_cost(hyper.prior_cost)),
            constant_weights=fmap.constant_weights(),
            point=hyper.point_estimate,
            label_range=(LOG_COST_MIN, LOG_COST_MAX),
        )
        model.posterior()
        with self._lock:
            self._models[record.id] = (record.version, model)
        return model

    def predict(
        self,
        mission_id: str,
        window: Window,
        record: MissionRecord | None = None,
        step: int = 1,
    ) -> Prediction:
        """Prior cost, σ_p and confidence on a window of the scene grid (any position),
        one value per `step`×`step` block of cells (see `predict_window`); `record` (the
        mission as just read) saves a store query."""
        record = record or self.mission(mission_id)
        scene = self.scenes.open(record.scene)
        model = self.model(record)
        return predict_window(
            scene,
            record.featureset_id,
            model,
            window,
            (record.offset_x, record.offset_y),
            self.hyper(record).confidence_sigma,
            record.version,
            self.feature_map(record),
            step,
        )

    # --- what the vehicle did (GeoJSON, lon/lat WGS84 per RFC 7946) -----------------------

    def track_geojson(self, mission_id: str) -> dict:
        """The vehicle track (positions sent with the batches) as a LineString Feature."""
        record = self.mission(mission_id)
        grid = self.scenes.open(record.scene).grid
        points = self.missions.track(mission_id)
        coords: list = []
        if points:
            xs, ys = np.array(points).T
            lon, lat = transform_xy(xs, ys, grid.crs, "EPSG:4326")
            coords = np.round(np.stack([lon, lat], axis=1), 7).tolist()
        geometry = {"type": "LineString", "coordinates": coords} if len(coords) > 1 else None
        return {
            "type": "Feature",
            "geometry": geometry,
            "properties": {"mission": mission_id, "points": len(coords)},
        }

    def examples_geojson(self, mission_id: str, max_points: int = 5000) -> dict:
        """Training examples (cell centres, ln cost and cost) as a FeatureCollection of
        Points; an even subsample when there are more than `max_points`."""
        record = self.mission(mission_id)
        grid = self.scenes.open(record.scene).grid
        rows = self.missions.all_rows(mission_id)
        take = np.arange(len(rows))
        if len(rows) > max_points:
            take = np.linspace(0, len(rows) - 1, max_points).astype(np.int64)
        r, c = np.divmod(rows.cells[take], grid.width)
        lon, lat = transform_xy(*grid.rowcol_to_xy(r, c), grid.crs, "EPSG:4326")
        y = rows.y[take]
        features = [
            {
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [round(a, 7), round(b, 7)]},
                "properties": {
                    "log_cost": round(float(v), 4),
                    "cost": round(float(from_log_cost(v)), 1),
                },
            }
            for a, b, v in zip(lon.tolist(), lat.tolist(), y, strict=True)
        ]
        return {
            "type": "FeatureCollection",
            "features": features,
            "properties": {"total": len(rows)},
        }

    # --- stats, ARD, snapshots --------------------------------------------------------------

    def summary(self, mission_id: str) -> dict:
        record = self.mission(mission_id)
        model = self.model(record)
        post = model.posterior()
        return {
            "id": record.id,
            "scene": record.scene,
            "feature_set": record.featureset_id,
            "hyperparameters": record.params,
            "offset_m": [record.offset_x, record.offset_y],
            "model_version": record.version,
            "batches": record.n_batches,
            "samples_received": record.n_samples,
            "examples": round(record.stats.n),
            "independent_examples": round(model.data.n, 1),
            "log_evidence": model.log_evidence() if record.stats.n > 0 else 0.0,
            "component_sigma_l": _listed(model.group_sigma_l()),
            "weights": dict(zip(self.feature_names(record), post.mean.tolist(), strict=True)),
            "created_at": record.created_at,
            "updated_at": record.updated_at,
        }

    def mission_on_features(self, mission_id: str, kept: list[str]) -> MissionRecord:
        """A new mission like `mission_id` (scene, feature set, hyperparameters) using only
        the bands `kept` (e.g. those ARD kept), with their own alpha if it has one per band.
        With a prior cost the constant band stays: ARD pins an irrelevant constant at its
        prior mean, which the constant's weight then holds."""
        record = self.mission(mission_id)
        hyper = self.hyper(record)
        names = self.feature_names(record)
        if hyper.prior_cost is not None and CONSTANT_BAND in names and CONSTANT_BAND not in kept:
            kept = [*kept, CONSTANT_BAND]
        alpha = hyper.alpha
        if isinstance(alpha, list):
            alpha = [a for n, a in zip(names, alpha, strict=True) if n in kept]
        new = Hyperparameters(**{**hyper.to_dict(), "features": kept, "alpha": alpha})
        return self.create_mission(record.scene, new, record.featureset_id)

    def feature_selection(self, mission_id: str) -> tuple[ARDResult, list[str]]:
        """ARD on the mission's statistics as its model counts them (`correlation_m`): the
        result and the names of the kept features."""
        record = self.mission(mission_id)
        if record.stats.n < 2:
            raise InvalidParameters("feature selection needs at least 2 learned examples")
        result = ard(self.model(record).data)
        names = self.feature_names(record)
        return result, [names[i] for i in result.indices]

    def snapshot(self, mission_id: str) -> str:
        """Freeze the mission's model (β̂, V, feature set, version); returns the snapshot id."""
        record = self.mission(mission_id)
        model = self.model(record)
        post = model.posterior()
        snapshot_id = f"s{uuid.uuid4().hex[:12]}"
        fmap = self.feature_map(record)
        self.missions.save_snapshot(
            snapshot_id,
            record.id,
            record.version,
            record.featureset_id,
            {
                "mean": post.mean,
                "chol": post.chol,
                "sigma_l": np.float64(model.sigma_l),
                "confidence_sigma": np.float64(self.hyper(record).confidence_sigma),
                "bands": fmap.bands,
                "learner": np.int64(LEARNERS.index(fmap.learner)),
                **({} if post.row_noise is None else {"row_noise": post.row_noise}),
                **({} if post.cdf is None else {"cdf": post.cdf, "cdf_grid": post.cdf_grid}),
            },
        )
        return snapshot_id

    def predict_snapshot(self, snapshot_id: str, scene_name: str, window: Window) -> Prediction:
        """A snapshot's prediction on a window of another scene with the same feature set."""
        meta, arrays = self.missions.snapshot(snapshot_id)
        scene = self.scenes.open(scene_name)
        if feature_layer_name(meta["featureset_id"]) not in scene.layers:
            raise IncompatibleFeatureSet(
                f"snapshot {snapshot_id} uses feature set {meta['featureset_id']}; scene "
                f"{scene_name!r} has {', '.join(self._scene_featuresets(scene)) or 'none'}"
            )
        posterior = Posterior(
            arrays["mean"],
            arrays["chol"],
            arrays.get("row_noise"),
            arrays.get("cdf"),
            arrays.get("cdf_grid"),
        )
        model = FrozenModel(posterior, float(arrays["sigma_l"]))
        stack = self.featuresets.load(meta["featureset_id"]).names
        fmap = FeatureMap(
            tuple(stack),
            tuple(stack[int(i)] for i in arrays.get("bands", range(len(stack)))),
            LEARNERS[int(arrays.get("learner", 0))],
        )
        return predict_window(
            scene,
            meta["featureset_id"],
            model,
            window,
            (0.0, 0.0),
            float(arrays["confidence_sigma"]),
            meta["version"],
            fmap,
        )


class FrozenModel:
    """A snapshot's posterior and σ_l: predicts like a mission's model, learns nothing.
    A posterior with a noise per row (per component) has it in place of σ_l."""

    def __init__(self, posterior: Posterior, sigma_l: float) -> None:
        self.posterior = posterior
        self.sigma_l = sigma_l if posterior.row_noise is None else 0.0

    def predict(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.posterior.predict(X, self.sigma_l)

    def predict_stored(
        self, stored: np.ndarray, scale: np.ndarray, offset: np.ndarray, return_std: bool = True
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        return self.posterior.predict_stored(stored, scale, offset, self.sigma_l, return_std)


def predict_window(
    scene: Scene,
    featureset_id: str,
    model: BayesianLinearModel | FrozenModel,
    window: Window,
    offset: tuple[float, float],
    confidence_sigma: float,
    version: int,
    fmap: FeatureMap,
    step: int = 1,
) -> Prediction:
    """Prediction on `window` of the scene grid, features read through the paging cache;
    `fmap`: stack rows → what the model's weights multiply.

    step > 1: a coarse prediction, one value per block of step×step cells from the
    window's origin (the prediction at the block's cell (step // 2, step // 2)), for
    ceil(rows / step) × ceil(cols / step) blocks; the returned window is the cells those
    blocks cover (the window rounded up to whole blocks).
    """
    if step < 1:
        raise InvalidParameters(f"step must be a whole number of cells ≥ 1, got {step}")
    d_row, d_col = shift_cells(*offset, scene.grid.resolution)
    reader = scene.reader(feature_layer_name(featureset_id))
    height, width = scene.grid.height, scene.grid.width
    if step > 1:
        n_rows, n_cols = -(-int(window.height) // step), -(-int(window.width) // step)
        window = Window(window.col_off, window.row_off, n_cols * step, n_rows * step)
        rows = int(window.row_off) + d_row + step // 2 + step * np.arange(n_rows)
        cols = int(window.col_off) + d_col + step // 2 + step * np.arange(n_cols)
        rr, cc = np.meshgrid(rows, cols, indexing="ij")
        inside = (rr >= 0) & (rr < height) & (cc >= 0) & (cc < width)
        mu, sigma, valid = _outside(inside.shape)
        if inside.any():  # only the scene's cells are predicted (a far patch may hang over)
            mu[inside], sigma[inside], valid[inside] = predict_cells(
                model, reader, rr[inside], cc[inside], fmap
            )
    else:
        r0, c0 = int(window.row_off) + d_row, int(window.col_off) + d_col
        r1, c1 = r0 + int(window.height), c0 + int(window.width)
        mu, sigma, valid = _outside((r1 - r0, c1 - c0))
        i0, i1, j0, j1 = max(r0, 0), min(r1, height), max(c0, 0), min(c1, width)
        if i0 < i1 and j0 < j1:  # the part of the window on the scene
            part = Window(j0, i0, j1 - j0, i1 - i0)
            at = np.s_[i0 - r0 : i1 - r0, j0 - c0 : j1 - c0]
            mu[at], sigma[at], valid[at] = predict_stack(model, reader, part, fmap)
    cost = np.where(valid, from_log_cost(mu), np.nan).astype(np.float32)
    sigma = np.where(valid, sigma, np.nan).astype(np.float32)
    return Prediction(window, cost, sigma, valid & (sigma < confidence_sigma), version, mu)


def _outside(shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """μ, σ_p (NaN) and validity (False) of cells off the scene."""
    return (
        np.full(shape, np.nan, np.float32),
        np.full(shape, np.nan, np.float32),
        np.zeros(shape, bool),
    )


def predict_stack(
    model: BayesianLinearModel | FrozenModel,
    reader: RasterReader,
    window: Window,
    fmap: FeatureMap,
    return_std: bool = True,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """μ and (if `return_std`) σ_p of ln cost, (rows, cols) float32, and validity on a window
    of a feature-stack reader. The seed learner predicts on the stored int8 values with the
    decode folded into its weights; expanded learners decode and map the stack rows."""
    if fmap.learner == "seed":
        stored, scale, offset = stored_features(reader, window, fmap.bands)
        valid = ~np.ma.getmaskarray(stored).any(axis=0)
        out = model.predict_stored(np.ma.getdata(stored), scale, offset, return_std=return_std)
        mu, sigma = out if return_std else (out, None)
    else:
        values = reader.read_values(window)
        valid = ~np.ma.getmaskarray(values)[fmap.bands].any(axis=0)
        k, rows, cols = values.shape
        X = np.moveaxis(np.ma.getdata(values), 0, -1).reshape(-1, k)
        mu, sigma = model.predict(np.ascontiguousarray(fmap(X)))
        mu, sigma = mu.reshape(rows, cols), sigma.reshape(rows, cols)
        sigma = sigma if return_std else None
    mu = mu.astype(np.float32, copy=False)
    return mu, (None if sigma is None else sigma.astype(np.float32, copy=False)), valid


def predict_cells(
    model: BayesianLinearModel | FrozenModel,
    reader: RasterReader,
    rows: np.ndarray,
    cols: np.ndarray,
    fmap: FeatureMap,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """μ and σ_p of ln cost (n,) float32 and validity at cells (rows, cols) (n,) of a
    feature-stack reader (cells outside it are invalid)."""
    values = reader.gather(rows, cols)
    valid = ~np.ma.getmaskarray(values)[:, fmap.bands].any(axis=1)
    mu, sigma = model.predict(np.ascontiguousarray(fmap(np.ma.getdata(values))))
    return mu.astype(np.float32, copy=False), sigma.astype(np.float32, copy=False), valid


def stored_features(
    reader: RasterReader, window: Window, bands: np.ndarray | None = None
) -> tuple[np.ma.MaskedArray, np.ndarray, np.ndarray]:
    """The stored values (k, rows, cols) of a feature window (masked where no data) and the
    (k,) scale and offset that decode them (x = stored·scale + offset): the form
    `predict_stored` takes, with no float copy of the features."""
    idx = list(range(reader.count)) if bands is None else [int(b) for b in bands]
    scale = np.array([reader.scales[b] for b in idx], np.float64)
    offset = np.array([reader.offsets[b] for b in idx], np.float64)
    return reader.read(window, idx), scale, offset


def _rows_features(cells: np.ndarray, X: np.ndarray, rows: CellExamples) -> np.ndarray:
    """Features (m, k) of ledger `rows`, whose cells are among `cells` (n,) with features
    X (n, k) (a cell listed twice has the same features both times)."""
    order = np.argsort(cells, kind="stable")
    at = np.searchsorted(cells[order], rows.cells)
    return X[order[at]]


def _listed(values: np.ndarray | None) -> list[float] | None:
    return None if values is None else [float(v) for v in values]


def _same_features(a: MissionRecord, b: MissionRecord) -> bool:
    """Whether two states of a mission read the same features for a cell."""
    return (a.featureset_id, a.offset_x, a.offset_y, a.params) == (
        b.featureset_id,
        b.offset_x,
        b.offset_y,
        b.params,
    )


def _feature_map(stack_names: list[str] | tuple[str, ...], hyper: Hyperparameters) -> FeatureMap:
    used = None if hyper.features is None else tuple(hyper.features)
    return FeatureMap(tuple(stack_names), used, hyper.learner)


def _stats_close(a: SufficientStats, b: SufficientStats) -> bool:
    scale = max(1.0, float(np.abs(b.G).max(initial=0.0)), abs(b.yy))
    return bool(
        np.allclose(a.G, b.G, rtol=STATS_RTOL, atol=STATS_RTOL * scale)
        and np.allclose(a.b, b.b, rtol=STATS_RTOL, atol=STATS_RTOL * scale)
        and np.allclose(a.q, b.q, rtol=STATS_RTOL, atol=STATS_RTOL * scale)
        and np.array_equal(a.thresholds, b.thresholds)
        and np.allclose(a.below, b.below, rtol=STATS_RTOL, atol=STATS_RTOL * scale)
        and math.isclose(a.yy, b.yy, rel_tol=STATS_RTOL, abs_tol=STATS_RTOL * scale)
        and math.isclose(a.n, b.n, rel_tol=STATS_RTOL, abs_tol=STATS_RTOL)
    )
