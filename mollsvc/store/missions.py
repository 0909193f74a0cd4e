"""The mission store: missions, their ledgers, applied batches and snapshots, in one database.

A batch is applied in a transaction that locks its mission row (SQLite: BEGIN IMMEDIATE;
PostgreSQL: SELECT … FOR UPDATE), so concurrent writers serialise per mission and a crash
at any point leaves exactly the committed (acknowledged) batches applied. SQLite runs in
WAL mode with synchronous=FULL: a commit is on disk before it is acknowledged. Batches
written from concurrent threads share transactions (`apply`, group commit): one commit
(one fsync) for all the batches queued while the previous one committed.
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import TypeVar

import numpy as np
import orjson
from sqlalchemy import (
    Engine,
    Row,
    Table,
    bindparam,
    create_engine,
    event,
    func,
    insert,
    inspect,
    select,
    update,
)
from sqlalchemy.engine import Connection

from mollsvc.errors import MissionNotFound, SnapshotNotFound
from mollsvc.learning import SufficientStats
from mollsvc.ledger import CellExamples
from mollsvc.store import schema
from mollsvc.store.group_commit import GroupCommit, Job

# batches at most in one group-committed transaction
MAX_GROUP = 32
T = TypeVar("T")

# the statements of every batch's transaction, built once: building them per call cost
# about 1.5 ms of a batch's time on the writer (statement objects, their cache keys)
_missions, _batches = schema.missions.c, schema.batches.c
_MISSION_STAMP = select(_missions.version, _missions.updated_at).where(
    _missions.id == bindparam("key")
)
_LOCK_MISSION = _MISSION_STAMP.with_for_update()
_MISSION_ROW = select(schema.missions).where(_missions.id == bindparam("key"))
_UPDATE_MISSION = update(schema.missions).where(_missions.id == bindparam("key"))
_APPLIED_BATCH = select(_batches.counts).where(
    _batches.mission_id == bindparam("mission"), _batches.batch_id == bindparam("batch")
)
_INSERT_BATCH = insert(schema.batches)


def now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def pack_arrays(arrays: dict[str, np.ndarray]) -> bytes:
    """Arrays as an npz blob (exact float64)."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def unpack_arrays(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as npz:
        return {k: npz[k] for k in npz.files}


@dataclass(frozen=True)
class MissionRecord:
    """A mission as stored. `params` holds the hyperparameters (JSON-able); offsets are the
    alignment shift (east, north) in metres added to vehicle positions to find imagery."""

    id: str
    scene: str
    featureset_id: str
    params: dict
    stats: SufficientStats
    offset_x: float = 0.0
    offset_y: float = 0.0
    version: int = 0
    n_batches: int = 0
    n_samples: int = 0
    created_at: str = field(default_factory=now)
    updated_at: str = field(default_factory=now)

    def evolve(self, **changes: object) -> MissionRecord:
        return replace(self, **changes)


def _record(row: object) -> MissionRecord:
    return MissionRecord(
        id=row.id,
        scene=row.scene,
        featureset_id=row.featureset_id,
        params=json.loads(row.params),
        stats=SufficientStats.from_arrays(unpack_arrays(row.stats)),
        offset_x=row.offset_x,
        offset_y=row.offset_y,
        version=row.version,
        n_batches=row.n_batches,
        n_samples=row.n_samples,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _values(record: MissionRecord) -> dict:
    return {
        "id": record.id,
        "scene": record.scene,
        "featureset_id": record.featureset_id,
        "params": json.dumps(record.params, sort_keys=True),
        "stats": pack_arrays(record.stats.to_arrays()),
        "offset_x": record.offset_x,
        "offset_y": record.offset_y,
        "version": record.version,
        "n_batches": record.n_batches,
        "n_samples": record.n_samples,
        "created_at": record.created_at,
        "updated_at": record.updated_at,
    }


class MissionTransaction:
    """Reads and writes of one mission inside one locked transaction."""

    def __init__(self, conn: Connection, record: MissionRecord) -> None:
        self.conn = conn
        self.record = record

    def applied_batch(self, batch_id: str) -> dict | None:
        """The stored result of `batch_id` if it was applied before, else None."""
        row = self.conn.execute(
            _APPLIED_BATCH, {"mission": self.record.id, "batch": batch_id}
        ).first()
        return json.loads(row.counts) if row else None

    def ledger_rows(self, cells: np.ndarray) -> CellExamples:
        """The ledger rows of `cells` that exist (one statement, driver-level for speed)."""
        unique = np.unique(np.asarray(cells, np.int64)).tolist()
        if not unique:
            return CellExamples.empty()
        if self.conn.dialect.name == "postgresql":
            sql = (
                "SELECT cell, bucket, sum_y, count FROM ledger "
                "WHERE mission_id = %s AND cell = ANY(%s)"
            )
            params: tuple = (self.record.id, unique)
        else:
            sql = (
                "SELECT cell, bucket, sum_y, count FROM ledger "
                "WHERE mission_id = ? AND cell IN (SELECT value FROM json_each(?))"
            )
            params = (self.record.id, orjson.dumps(unique).decode())
        cursor = self.conn.connection.cursor()  # the DB-API cursor: no per-row wrapping
        try:
            cursor.execute(sql, params)
            return _examples(cursor.fetchall())
        finally:
            cursor.close()

    def write_rows(self, rows: CellExamples) -> None:
        """Insert or replace ledger rows (one statement)."""
        if not len(rows):
            return
        upsert = (
            " ON CONFLICT (mission_id, cell) DO UPDATE SET bucket = excluded.bucket, "
            "sum_y = excluded.sum_y, count = excluded.count"
        )
        columns = (
            rows.cells.tolist(),
            rows.bucket.tolist(),
            rows.sum_y.tolist(),
            rows.count.tolist(),
        )
        if self.conn.dialect.name == "postgresql":
            sql = (
                "INSERT INTO ledger (mission_id, cell, bucket, sum_y, count) "
                "SELECT %s, * FROM unnest(%s::bigint[], %s::bigint[], %s::float8[], %s::bigint[])"
            )
            self.conn.exec_driver_sql(sql + upsert, (self.record.id, *columns))
        else:
            sql = (
                "INSERT INTO ledger (mission_id, cell, bucket, sum_y, count) "
                "SELECT ?, json_extract(j.value, '$[0]'), json_extract(j.value, '$[1]'), "
                "json_extract(j.value, '$[2]'), json_extract(j.value, '$[3]') "
                "FROM json_each(?) AS j WHERE true"
            )
            # orjson: 0.45 ms for 2 000 rows where json.dumps took 2.9 ms, with the GIL held
            # (a tenth of the GIL's time under the vehicle load); text, as a BLOB would be
            # read as SQLite's binary JSONB
            packed = orjson.dumps(list(zip(*columns, strict=True))).decode()
            self.conn.exec_driver_sql(sql + upsert, (self.record.id, packed))

    def all_rows(self) -> CellExamples:
        """Every ledger row of the mission, by cell."""
        return _all_rows(self.conn, self.record.id)

    def record_batch(
        self,
        batch_id: str,
        version: int,
        counts: dict,
        vehicle: tuple[float, float] | None = None,
    ) -> None:
        """Mark a batch applied, with its counts and the vehicle position (scene CRS, m)."""
        self.conn.execute(
            _INSERT_BATCH,
            {
                "mission_id": self.record.id,
                "batch_id": batch_id,
                "version": version,
                "counts": json.dumps(counts),
                "applied_at": now(),
                "vehicle_x": None if vehicle is None else vehicle[0],
                "vehicle_y": None if vehicle is None else vehicle[1],
            },
        )

    def save(self, record: MissionRecord) -> None:
        """Store the mission's new state (statistics, offset, version, …)."""
        record = record.evolve(updated_at=now())
        values = _values(record)
        values["key"] = values.pop("id")
        self.conn.execute(_UPDATE_MISSION, values)
        self.record = record


class MissionStore:
    """Missions in a database given by an SQLAlchemy URL (sqlite:///… or postgresql://…)."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.engine = engine_for(url)
        self._group = GroupCommit(self._run_group, MAX_GROUP)
        # SQLite has one writer: queue this process's transactions behind the groups instead
        # of letting them poll SQLite's busy handler (unfair: seconds-long waits under load);
        # PostgreSQL locks per mission row, so its transactions go straight in
        self._sqlite = url.startswith("sqlite")
        # the last committed record of each mission this process wrote: a transaction whose
        # row has the same (version, updated_at) takes it instead of decoding the row again
        self._latest: dict[str, MissionRecord] = {}
        self._latest_lock = threading.Lock()
        schema.metadata.create_all(self.engine)
        _add_missing_columns(self.engine)

    @classmethod
    def for_data_dir(cls, data_dir: str | Path, url: str | None = None) -> MissionStore:
        """The store at `url`, default SQLite `DATA_DIR/mollsvc.db`."""
        if url is None:
            Path(data_dir).mkdir(parents=True, exist_ok=True)
            url = f"sqlite:///{Path(data_dir).resolve() / 'mollsvc.db'}"
        return cls(url)

    def create(self, record: MissionRecord) -> None:
        with self.engine.begin() as conn:
            conn.execute(insert(schema.missions).values(**_values(record)))

    def _row(self, table: Table, key: str, missing: type[Exception], what: str) -> Row:
        with self.engine.connect() as conn:
            row = conn.execute(select(table).where(table.c.id == key)).first()
        if row is None:
            raise missing(f"no {what} {key!r}")
        return row

    def get(self, mission_id: str) -> MissionRecord:
        return _record(self._row(schema.missions, mission_id, MissionNotFound, "mission"))

    def stamp(self, mission_id: str) -> tuple[int, str]:
        """(model version, updated_at) of a mission: a cheap query that tells whether a
        record read earlier is still current (every save changes updated_at)."""
        t = schema.missions.c
        with self.engine.connect() as conn:
            row = conn.execute(select(t.version, t.updated_at).where(t.id == mission_id)).first()
        if row is None:
            raise MissionNotFound(f"no mission {mission_id!r}")
        return int(row.version), row.updated_at

    def ids(self) -> list[str]:
        with self.engine.connect() as conn:
            return list(
                conn.execute(select(schema.missions.c.id).order_by(schema.missions.c.created_at))
                .scalars()
                .all()
            )

    @contextmanager
    def transaction(self, mission_id: str) -> Iterator[MissionTransaction]:
        """A transaction holding the mission's lock; commits when the block succeeds."""
        with (
            self._group.exclusive() if self._sqlite else contextlib.nullcontext(),
            self.engine.connect().execution_options(write_lock=True) as conn,
            conn.begin(),
        ):
            txn = self._locked(conn, mission_id, self._known(mission_id))
            yield txn
        self._remember([txn.record])

    def apply(self, mission_id: str, work: Callable[[MissionTransaction], T]) -> T:
        """`work(txn)` in a transaction holding the mission's lock; returns its result once
        committed (durable). Calls from concurrent threads share one transaction and one
        commit (group commit, in the order they came, grouped by mission); a `work` that
        raises is rolled back alone (a savepoint) and its caller gets the error."""
        return self._group.run(mission_id, work)

    def _run_group(self, jobs: list[Job]) -> None:
        records: dict[str, MissionRecord] = {}
        with (
            self.engine.connect().execution_options(write_lock=True) as conn,
            conn.begin(),
        ):
            for job in jobs:
                savepoint = conn.begin_nested()
                try:
                    txn = self._locked(conn, job.key, records.get(job.key) or self._known(job.key))
                    job.result = job.work(txn)
                except Exception as exc:
                    savepoint.rollback()
                    job.error = exc
                else:
                    savepoint.commit()
                    records[job.key] = txn.record
        self._remember(list(records.values()))

    def _known(self, mission_id: str) -> MissionRecord | None:
        with self._latest_lock:
            return self._latest.get(mission_id)

    def _remember(self, records: list[MissionRecord]) -> None:
        """Keep the records of a committed transaction."""
        with self._latest_lock:
            self._latest.update((r.id, r) for r in records)

    def _locked(
        self, conn: Connection, mission_id: str, known: MissionRecord | None
    ) -> MissionTransaction:
        """The mission's row locked in `conn`'s transaction; `known` when it is that row."""
        query = _LOCK_MISSION if conn.dialect.name == "postgresql" else _MISSION_STAMP
        stamp = conn.execute(query, {"key": mission_id}).first()
        if stamp is None:
            raise MissionNotFound(f"no mission {mission_id!r}")
        if known is None or (known.version, known.updated_at) != tuple(stamp):
            row = conn.execute(_MISSION_ROW, {"key": mission_id}).first()
            known = _record(row)
        return MissionTransaction(conn, known)

    def all_rows(self, mission_id: str) -> CellExamples:
        """Every ledger row of a mission, by cell."""
        with self.engine.connect() as conn:
            return _all_rows(conn, mission_id)

    def batch_ids(self, mission_id: str) -> set[str]:
        with self.engine.connect() as conn:
            return set(
                conn.execute(
                    select(schema.batches.c.batch_id).where(
                        schema.batches.c.mission_id == mission_id
                    )
                ).scalars()
            )

    def track(self, mission_id: str) -> list[tuple[float, float]]:
        """Vehicle positions (scene CRS, m) of the applied batches that had one, in order."""
        t = schema.batches.c
        with self.engine.connect() as conn:
            rows = conn.execute(
                select(t.vehicle_x, t.vehicle_y)
                .where(t.mission_id == mission_id, t.vehicle_x.is_not(None))
                .order_by(t.applied_at)
            ).all()
        return [(float(x), float(y)) for x, y in rows]

    def count_rows(self, mission_id: str) -> int:
        with self.engine.connect() as conn:
            return int(
                conn.execute(
                    select(func.count())
                    .select_from(schema.ledger)
                    .where(schema.ledger.c.mission_id == mission_id)
                ).scalar_one()
            )

    def save_snapshot(
        self, snapshot_id: str, mission_id: str, version: int, featureset_id: str, model: dict
    ) -> None:
        with self.engine.begin() as conn:
            conn.execute(
                insert(schema.snapshots).values(
                    id=snapshot_id,
                    mission_id=mission_id,
                    version=version,
                    featureset_id=featureset_id,
                    model=pack_arrays(model),
                    created_at=now(),
                )
            )

    def snapshot(self, snapshot_id: str) -> tuple[dict, dict[str, np.ndarray]]:
        """(metadata, model arrays) of a snapshot."""
        row = self._row(schema.snapshots, snapshot_id, SnapshotNotFound, "snapshot")
        meta = {
            "id": row.id,
            "mission_id": row.mission_id,
            "version": row.version,
            "featureset_id": row.featureset_id,
            "created_at": row.created_at,
        }
        return meta, unpack_arrays(row.model)


def _examples(rows: list) -> CellExamples:
    if not rows:
        return CellExamples.empty()
    cols = list(zip(*rows, strict=True))
    return CellExamples(
        np.array(cols[0], np.int64),
        np.array(cols[1], np.int64),
        np.array(cols[2], np.float64),
        np.array(cols[3], np.int64),
    )


def _all_rows(conn: Connection, mission_id: str) -> CellExamples:
    t = schema.ledger.c
    return _examples(
        conn.execute(
            select(t.cell, t.bucket, t.sum_y, t.count)
            .where(t.mission_id == mission_id)
            .order_by(t.cell)
        ).all()
    )


def _add_missing_columns(engine: Engine) -> None:
    """Bring tables made by an older version up to date: add the nullable columns they lack
    (create_all never alters an existing table)."""
    inspector = inspect(engine)
    with engine.begin() as conn:
        for table in schema.metadata.sorted_tables:
            have = {c["name"] for c in inspector.get_columns(table.name)}
            for column in table.columns:
                if column.name not in have and column.nullable:
                    kind = column.type.compile(dialect=engine.dialect)
                    conn.exec_driver_sql(
                        f'ALTER TABLE {table.name} ADD COLUMN "{column.name}" {kind}'
                    )


def engine_for(url: str) -> Engine:
    """An engine for an SQLAlchemy URL: SQLite in WAL mode with BEGIN IMMEDIATE for writers
    (execution option write_lock=True), or PostgreSQL through psycopg 3."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"timeout": 60})

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn: object, record: object) -> None:
            dbapi_conn.isolation_level = None  # let BEGIN below start transactions
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=FULL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn: Connection) -> None:
            # writers take the lock up front (no deadlocking upgrade); readers defer
            immediate = conn.get_execution_options().get("write_lock", False)
            conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

        return engine
    if url.startswith("postgresql://"):
        url = "postgresql+psycopg://" + url.removeprefix("postgresql://")
    return create_engine(url, pool_pre_ping=True)
