"""The reversible-learning ledger (DESIGN.md §2): one example per cell, the mean ln cost of
the estimates at the cell's closest range bucket; estimates beyond the maximum range are
ignored, unusable samples rejected by reason; batches are idempotent on their id.

First the pure policy (`merge`) against the rule written out by hand, then the same rule
through `MissionService.ingest` over SQLite and PostgreSQL, where the mission statistics must
equal statistics computed from scratch with the cell features read straight from the
scene's feature COG.
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from missions_helpers import (
    DECODE_RTOL,
    HYPER,
    Grid,
    Samples,
    assert_same_rows,
    assert_same_stats,
    assert_stats_close,
    batch_at_cells,
    feature_raster,
    random_log,
    reference_examples,
    reference_from_ledger,
    reference_stats,
)
from pyproj import Transformer

from mollsvc.errors import MissionNotFound
from mollsvc.ledger import CellExamples, LedgerPolicy, merge
from mollsvc.service.missions import MissionService, SampleBatch
from mollsvc.store import MissionStore
from tiles.store import SceneStore

LN = math.log


def rows(cells, bucket, sum_y, count) -> CellExamples:
    return CellExamples(
        np.array(cells, np.int64),
        np.array(bucket, np.int64),
        np.array(sum_y, np.float64),
        np.array(count, np.int64),
    )


def as_dict(examples: CellExamples) -> dict[int, tuple[int, float, int]]:
    return {
        int(c): (int(b), float(s), int(n))
        for c, b, s, n in zip(
            examples.cells, examples.bucket, examples.sum_y, examples.count, strict=True
        )
    }


def tally(update) -> dict[str, int]:
    """The policy counts of a LedgerUpdate or an IngestResult."""
    return {
        "new": update.new_cells,
        "replaced": update.replaced,
        "averaged": update.averaged,
        "farther": update.ignored_farther,
    }


# --- the pure policy ---------------------------------------------------------------------


def test_range_buckets_are_floor_of_range_over_bucket_width():
    policy = LedgerPolicy(max_range_m=9.0, range_bucket_m=0.75)
    ranges = np.array([0.0, 0.74, 0.75, 1.49, 1.5, 8.99, 9.0])
    np.testing.assert_array_equal(policy.bucket(ranges), [0, 0, 1, 1, 2, 11, 12])


def test_merge_replaces_an_example_by_a_closer_estimate_and_unlearns_the_old_one():
    existing = rows([7], [6], [2 * LN(40)], [2])
    update = merge(existing, [7], [2], [LN(20)])
    assert as_dict(update.unlearn) == {7: (6, 2 * LN(40), 2)}
    assert as_dict(update.learn) == {7: (2, LN(20), 1)}
    assert tally(update) == {"new": 0, "replaced": 1, "averaged": 0, "farther": 0}


def test_merge_ignores_an_estimate_farther_than_the_cells_best():
    update = merge(rows([7], [6], [LN(40)], [1]), [7], [9], [LN(65535)])
    assert len(update.learn) == len(update.unlearn) == 0
    assert tally(update) == {"new": 0, "replaced": 0, "averaged": 0, "farther": 1}


def test_merge_averages_estimates_of_the_same_bucket_into_the_one_example():
    existing = rows([7], [6], [2 * LN(40)], [2])
    update = merge(existing, [7, 7], [6, 6], [LN(100), LN(1000)])
    assert as_dict(update.unlearn) == {7: (6, 2 * LN(40), 2)}
    (bucket, sum_y, count) = as_dict(update.learn)[7]
    assert (bucket, count) == (6, 4)
    assert sum_y == pytest.approx(2 * LN(40) + LN(100) + LN(1000), rel=1e-15)
    assert update.learn.y[0] == pytest.approx(np.mean([LN(40), LN(40), LN(100), LN(1000)]))
    assert (update.replaced, update.averaged) == (0, 2)


def test_merge_keeps_only_the_closest_bucket_of_a_batch_for_a_new_cell():
    update = merge(CellExamples.empty(), [3, 3, 3, 5], [4, 2, 2, 8], [LN(16), LN(50), LN(70), 9])
    learned = as_dict(update.learn)
    assert learned[3][0] == 2 and learned[3][2] == 2
    assert learned[3][1] == pytest.approx(LN(50) + LN(70))
    assert learned[5] == (8, 9.0, 1)
    assert len(update.unlearn) == 0
    assert tally(update) == {"new": 2, "replaced": 0, "averaged": 0, "farther": 1}


def test_merge_with_a_closer_and_a_same_bucket_estimate_keeps_only_the_closer():
    update = merge(rows([7], [6], [LN(40)], [1]), [7, 7], [6, 3], [LN(30), LN(300)])
    assert as_dict(update.learn) == {7: (3, LN(300), 1)}
    assert as_dict(update.unlearn) == {7: (6, LN(40), 1)}
    assert (update.replaced, update.averaged, update.ignored_farther) == (1, 0, 1)


def test_merge_leaves_existing_rows_of_cells_the_batch_does_not_touch():
    existing = rows([1, 9, 12], [3, 5, 1], [LN(20), LN(30), LN(40)], [1, 1, 1])
    update = merge(existing, [9], [2], [LN(90)])
    assert as_dict(update.unlearn) == {9: (5, LN(30), 1)}
    assert as_dict(update.learn) == {9: (2, LN(90), 1)}


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_merging_in_any_order_and_batching_ends_at_the_closest_bucket_mean(seed):
    """Sequential merges of shuffled, randomly split estimates: every unlearned row is exactly
    the row learned before for that cell, and the final ledger is the by-hand rule."""
    rng = np.random.default_rng(seed)
    n = 600
    cells = rng.integers(0, 40, n)
    bucket = rng.integers(0, 8, n)
    y = rng.uniform(LN(16), LN(65535), n)
    expected: dict[int, tuple[int, list[float]]] = {}
    for c, b, v in zip(cells.tolist(), bucket.tolist(), y.tolist(), strict=True):
        if c not in expected or b < expected[c][0]:
            expected[c] = (b, [v])
        elif b == expected[c][0]:
            expected[c][1].append(v)

    order = rng.permutation(n)
    cuts = np.sort(rng.choice(np.arange(1, n), 25, replace=False))
    ledger: dict[int, tuple[int, float, int]] = {}
    for part in np.split(order, cuts):
        existing = rows(
            list(ledger),
            [v[0] for v in ledger.values()],
            [v[1] for v in ledger.values()],
            [v[2] for v in ledger.values()],
        )
        update = merge(existing, cells[part], bucket[part], y[part])
        for cell, row in as_dict(update.unlearn).items():
            assert ledger[cell] == row
        assert set(as_dict(update.unlearn)) <= set(as_dict(update.learn))
        ledger.update(as_dict(update.learn))

    assert set(ledger) == set(expected)
    for cell, (b, values) in expected.items():
        assert ledger[cell][0] == b and ledger[cell][2] == len(values)
        assert ledger[cell][1] / ledger[cell][2] == pytest.approx(np.mean(values), rel=1e-12)


# --- through the service ------------------------------------------------------------------


@pytest.fixture
def service(mission_scene, store_url) -> MissionService:
    data_dir, _ = mission_scene
    return MissionService(SceneStore(data_dir), MissionStore(store_url))


@pytest.fixture
def mission(service, mission_scene) -> str:
    _, scene = mission_scene
    return service.create_mission(scene.name, HYPER).id


@pytest.fixture(scope="module")
def features(mission_scene) -> np.ndarray:
    _, scene = mission_scene
    return feature_raster(scene, scene.manifest["default_feature_set"])


@pytest.fixture(scope="module")
def grid(mission_scene) -> Grid:
    return Grid.of(mission_scene[1])


A, B, C = (100, 200), (101, 200), (300, 400)


def cell(grid: Grid, rc) -> int:
    return int(grid.cell_id(*rc))


def at(grid: Grid, batch_id: str, cells_costs_ranges) -> SampleBatch:
    """A batch of samples at cell centres: [((row, col), cost, range_m), …]."""
    rcs, costs, ranges = zip(*cells_costs_ranges, strict=True)
    r, c = zip(*rcs, strict=True)
    return batch_at_cells(grid, batch_id, r, c, costs, ranges)


def stats_of(service, mission_id):
    return service.missions.get(mission_id).stats


def counts(result) -> dict:
    d = result.to_dict()
    d.pop("duplicate")
    return d


def test_a_closer_estimate_replaces_the_example_in_the_mission_statistics(
    service, mission, grid, features
):
    service.ingest(mission, at(grid, "b1", [(A, 40.0, 6.0), (B, 300.0, 6.0)]))
    result = service.ingest(mission, at(grid, "b2", [(A, 20.0, 1.0)]))
    assert (result.new_cells, result.replaced, result.accepted, result.n_examples) == (0, 1, 1, 2)
    ref = reference_stats(features, [cell(grid, A), cell(grid, B)], [LN(20), LN(300)])
    assert_stats_close(stats_of(service, mission), ref, DECODE_RTOL)
    assert as_dict(service.missions.all_rows(mission))[cell(grid, A)] == (1, LN(20), 1)


def test_a_batch_sent_while_a_patch_is_computed_is_delayed_never_lost(
    service, mission, grid, features
):
    service.precedence.max_wait_s = 0.02
    with service.precedence.urgent():  # the patch outlives every pause of the batch
        result = service.ingest(mission, at(grid, "b1", [(A, 40.0, 2.0), (B, 300.0, 6.0)]))
    assert (result.new_cells, result.accepted, result.n_examples) == (2, 2, 2)
    ref = reference_stats(features, [cell(grid, A), cell(grid, B)], [LN(40), LN(300)])
    assert_stats_close(stats_of(service, mission), ref, DECODE_RTOL)


def test_a_farther_estimate_is_ignored_and_keeps_the_model_version(
    service, mission, grid, features
):
    first = service.ingest(mission, at(grid, "b1", [(A, 40.0, 2.0)]))
    before = stats_of(service, mission)
    result = service.ingest(mission, at(grid, "b2", [(A, 65535.0, 8.9)]))
    assert tally(result) == {"new": 0, "replaced": 0, "averaged": 0, "farther": 1}
    assert result.accepted == 1
    assert result.model_version == first.model_version == service.mission(mission).version
    after = stats_of(service, mission)
    np.testing.assert_array_equal(after.G, before.G)
    np.testing.assert_array_equal(after.b, before.b)
    assert_stats_close(after, reference_stats(features, [cell(grid, A)], [LN(40)]), DECODE_RTOL)


def test_estimates_in_the_same_range_bucket_average_into_one_example(
    service, mission, grid, features
):
    # 3.0 m, 3.1 m and 3.7 m all fall in bucket floor(r / 0.75 m) = 4
    service.ingest(mission, at(grid, "b1", [(A, 30.0, 3.0), (C, 16.0, 0.2)]))
    result = service.ingest(mission, at(grid, "b2", [(A, 90.0, 3.7), (A, 500.0, 3.1)]))
    assert (result.averaged, result.replaced, result.new_cells) == (2, 0, 0)
    mean = np.mean([LN(30), LN(90), LN(500)])
    ref = reference_stats(features, [cell(grid, A), cell(grid, C)], [mean, LN(16)])
    assert_stats_close(stats_of(service, mission), ref, DECODE_RTOL)
    bucket, sum_y, count = as_dict(service.missions.all_rows(mission))[cell(grid, A)]
    assert (bucket, count) == (4, 3) and sum_y / count == pytest.approx(mean, rel=1e-14)


def test_estimates_beyond_the_maximum_range_are_ignored_and_counted(
    service, mission, grid, features
):
    result = service.ingest(
        mission, at(grid, "b1", [(A, 40.0, 9.01), (B, 40.0, 50.0), (C, 70.0, 9.0)])
    )
    assert (result.ignored_range, result.accepted, result.new_cells) == (2, 1, 1)
    assert sum(result.rejected.values()) == 0
    assert set(as_dict(service.missions.all_rows(mission))) == {cell(grid, C)}
    assert_stats_close(
        stats_of(service, mission),
        reference_stats(features, [cell(grid, C)], [LN(70)]),
        DECODE_RTOL,
    )


def test_unusable_samples_are_rejected_by_reason_and_never_learned(
    service, mission, grid, features
):
    x, y = grid.centre(*A)
    x, y = float(x), float(y)
    left, top = grid.left, grid.top
    samples = [
        # usable: a saturated reading (clipped to 65535) and one below road (clipped to 16)
        (x, y, 1e6, 1.0),
        (x + 5.0, y, 3.0, 1.0),  # 10 cells east
        # non-finite position or range, or a negative range
        (math.nan, y, 40.0, 1.0),
        (x, math.inf, 40.0, 1.0),
        (x, y, 40.0, math.nan),
        (x, y, 40.0, -0.5),
        # bad cost: not finite, not positive, or absurdly large
        (x, y, math.nan, 1.0),
        (x, y, math.inf, 1.0),
        (x, y, 0.0, 1.0),
        (x, y, -16.0, 1.0),
        (x, y, 1.000001e6, 1.0),
        # outside the scene
        (left - 0.01, y, 40.0, 1.0),
        (x, top + 3.0, 40.0, 1.0),
    ]
    batch = SampleBatch.from_rows("dirty", samples)
    result = service.ingest(mission, batch)
    assert result.rejected == {"non_finite": 4, "bad_cost": 5, "outside_scene": 2}
    assert (result.received, result.accepted, result.ignored_range) == (13, 2, 0)
    assert result.accepted + result.ignored_range + sum(result.rejected.values()) == 13
    east_cell = cell(grid, (A[0], A[1] + 10))
    ref = reference_stats(features, [cell(grid, A), east_cell], [LN(65535), LN(16)])
    assert_stats_close(stats_of(service, mission), ref, DECODE_RTOL)
    assert set(as_dict(service.missions.all_rows(mission))) == {cell(grid, A), east_cell}


def test_samples_given_in_another_crs_land_on_the_same_cells(service, mission, grid, features):
    to_lonlat = Transformer.from_crs("EPSG:32640", "EPSG:4326", always_xy=True)
    r = np.array([A[0], B[0], C[0]])
    c = np.array([A[1], B[1], C[1]])
    x, y = grid.centre(r, c)
    lon, lat = to_lonlat.transform(x, y)
    batch = SampleBatch("lonlat", lon, lat, np.array([16.0, 48.0, 10000.0]), np.full(3, 2.0))
    batch.crs = "EPSG:4326"
    result = service.ingest(mission, batch)
    assert result.new_cells == 3
    ref = reference_stats(features, grid.cell_id(r, c), [LN(16), LN(48), LN(10000)])
    assert_stats_close(stats_of(service, mission), ref, DECODE_RTOL)


def ingest_log(service, mission_id, samples: Samples, sizes, prefix):
    results = [service.ingest(mission_id, b) for b in samples.batches(sizes, prefix)]
    for r in results:
        assert not r.duplicate
        assert r.accepted + r.ignored_range + sum(r.rejected.values()) == r.received
    return results


def test_replaying_a_shuffled_log_gives_the_same_statistics_and_ledger(
    service, mission_scene, grid, features
):
    _, scene = mission_scene
    log = random_log(grid, 3000, seed=5)
    first = service.create_mission(scene.name, HYPER).id
    results = ingest_log(service, first, log, [500] * 6, "drive")

    rng = np.random.default_rng(6)
    shuffled = log.take(rng.permutation(len(log)))
    replay = service.create_mission(scene.name, HYPER).id
    replayed = ingest_log(service, replay, shuffled, [37, 900, 1, 1200, 862], "replay")

    a, b = stats_of(service, first), stats_of(service, replay)
    assert_same_stats(b, a, rtol=1e-9)
    rows_a, rows_b = service.missions.all_rows(first), service.missions.all_rows(replay)
    assert_same_rows(rows_b, rows_a)
    # both are the by-hand rule applied to the whole log
    expected = reference_examples(grid, log, HYPER.max_range_m, HYPER.range_bucket_m)
    assert_stats_close(a, reference_from_ledger(features, expected), DECODE_RTOL)
    assert set(rows_a.cells.tolist()) == set(expected)
    for counts_of in (results, replayed):
        assert sum(r.new_cells for r in counts_of) == len(expected)
        assert sum(r.ignored_range for r in counts_of) == int(
            (log.range_m > HYPER.max_range_m).sum()
        )
    # the log exercised every branch of the policy
    assert sum(r.replaced for r in results) > 50 and sum(r.averaged for r in results) > 50
    assert sum(r.ignored_farther for r in results) > 50


def test_a_retried_batch_changes_nothing_and_reports_its_original_counts(service, mission, grid):
    log = random_log(grid, 800, seed=8)
    first, second = log.take(slice(0, 400)), log.take(slice(400, 800))
    service.ingest(mission, first.batch("b-1"))
    original = service.ingest(mission, second.batch("b-2"))
    record = service.missions.get(mission)
    rows_before = service.missions.all_rows(mission)

    retry = service.ingest(mission, second.batch("b-2"))
    other_content = service.ingest(mission, first.batch("b-2"))
    for result in (retry, other_content):
        assert result.duplicate and not original.duplicate
        assert counts(result) == counts(original)
    after = service.missions.get(mission)
    np.testing.assert_array_equal(after.stats.G, record.stats.G)
    np.testing.assert_array_equal(after.stats.b, record.stats.b)
    assert after.version == record.version and after.n_batches == record.n_batches == 2
    assert after.n_samples == record.n_samples == 800
    assert service.missions.batch_ids(mission) == {"b-1", "b-2"}
    assert_same_rows(service.missions.all_rows(mission), rows_before, rtol=0)


def test_the_model_version_increments_only_when_an_example_changes(service, mission, grid):
    steps = [
        ("learn", [(A, 40.0, 5.0)], 1),
        ("farther", [(A, 16.0, 8.0)], 1),
        ("farther and beyond max range", [(A, 16.0, 8.0), (B, 16.0, 20.0)], 1),
        ("replace", [(A, 16.0, 1.0)], 2),
        ("average", [(A, 20.0, 1.2)], 3),
        ("new cell", [(C, 20.0, 1.2)], 4),
    ]
    assert service.mission(mission).version == 0
    for name, samples, version in steps:
        result = service.ingest(mission, at(grid, name, samples))
        assert result.model_version == version, name
        assert service.mission(mission).version == version, name
    retried = service.ingest(mission, at(grid, "learn", [(B, 40.0, 1.0)]))
    assert retried.duplicate and retried.model_version == 1  # the version it produced then
    record = service.missions.get(mission)
    assert (record.version, record.n_batches, round(record.stats.n)) == (4, 6, 2)


NOTHING_USABLE = {
    "empty": [],
    "all beyond max range": [[0, 0, 40.0, 9.5], [1, 0, 40.0, 30.0]],
    "all rejected": [[math.nan, 0, 40.0, 1.0], [0, 0, 0.0, 1.0], [-1e9, 0, 40.0, 1.0]],
}


@pytest.mark.parametrize("kind", list(NOTHING_USABLE))
def test_a_batch_with_nothing_usable_is_recorded_and_changes_nothing(service, mission, grid, kind):
    """A vehicle report whose estimates are all beyond max range (or all rejected, or none)
    is a normal event: it is counted, recorded for idempotency, and learns nothing."""
    service.ingest(mission, at(grid, "b1", [(A, 40.0, 2.0)]))
    before = service.missions.get(mission)
    x, y = grid.centre(*B)
    samples = [[x + dx, y + dy, cost, r] for dx, dy, cost, r in NOTHING_USABLE[kind]]
    result = service.ingest(mission, SampleBatch.from_rows(kind, samples))
    assert (result.received, result.accepted, result.new_cells) == (len(samples), 0, 0)
    assert result.ignored_range + sum(result.rejected.values()) == len(samples)
    assert result.model_version == before.version
    assert kind in service.missions.batch_ids(mission)
    assert_same_stats(service.missions.get(mission).stats, before.stats, rtol=0)


def test_verify_confirms_the_stored_statistics_and_repairs_tampered_ones(
    service, mission, grid, features, mission_scene, store_url
):
    log = random_log(grid, 1500, seed=9)
    ingest_log(service, mission, log, [700, 800], "v")
    fresh = MissionService(SceneStore(mission_scene[0]), MissionStore(store_url))
    assert fresh.verify(mission)

    with fresh.missions.transaction(mission) as txn:
        wrong = txn.record.stats.copy()
        wrong.learn(np.ones(wrong.k), 5.0)
        txn.save(txn.record.evolve(stats=wrong))
    version = fresh.missions.get(mission).version
    assert not fresh.verify(mission)
    assert fresh.verify(mission)
    repaired = fresh.missions.get(mission)
    assert repaired.version == version + 1
    expected = reference_examples(grid, log, HYPER.max_range_m, HYPER.range_bucket_m)
    assert_stats_close(repaired.stats, reference_from_ledger(features, expected), DECODE_RTOL)


def test_batches_sent_from_many_threads_at_once_end_as_the_same_batches_sent_in_turn(
    service, mission_scene, grid, features
):
    """Four vehicles' missions fed by four threads at once (group commit: batches share
    transactions) end with the ledger rule's examples of each mission's own log, every batch
    applied once; a batch for an unknown mission, sent among them, fails alone."""
    _, scene = mission_scene
    missions = [service.create_mission(scene.name, HYPER).id for _ in range(4)]
    logs = [random_log(grid, 2400, seed=60 + i) for i in range(4)]
    errors: list[BaseException] = []
    unknown: list[BaseException] = []
    start = threading.Barrier(5)

    def send(mission: str, log: Samples) -> None:
        start.wait()
        try:
            for b in log.batches([300] * 8, mission):
                service.ingest(mission, b)
        except BaseException as exc:  # reported by the assertion below
            errors.append(exc)

    def send_unknown() -> None:
        start.wait()
        try:
            service.ingest("m000000000000", logs[0].take(slice(0, 50)).batch("nobody"))
        except MissionNotFound as exc:
            unknown.append(exc)

    threads = [threading.Thread(target=send, args=ml) for ml in zip(missions, logs, strict=True)]
    threads.append(threading.Thread(target=send_unknown))
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == [] and len(unknown) == 1
    fresh = MissionService(SceneStore(mission_scene[0]), MissionStore(service.missions.url))
    for mission, log in zip(missions, logs, strict=True):
        expected = reference_examples(grid, log, HYPER.max_range_m, HYPER.range_bucket_m)
        record = fresh.missions.get(mission)
        assert record.n_batches == 8 and record.n_samples == 2400
        assert fresh.missions.batch_ids(mission) == {f"{mission}-{i}" for i in range(8)}
        assert_stats_close(record.stats, reference_from_ledger(features, expected), DECODE_RTOL)
        assert fresh.verify(mission)
