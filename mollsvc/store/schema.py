"""Tables of the mission store.

- missions: one row per mission — scene, feature set, hyperparameters, alignment offset,
  model version and the data statistics (an npz blob of float64 arrays);
- ledger: one row per (mission, scene cell) — the cell's training example;
- batches: the batch ids applied to a mission, with the counts they produced (idempotency)
  and the vehicle position (scene CRS) when the client sent it: the track;
- snapshots: frozen models (β, V) that other scenes with the same feature set can use.
"""

from sqlalchemy import (
    BigInteger,
    Column,
    Float,
    ForeignKey,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Table,
    Text,
)

metadata = MetaData()

missions = Table(
    "missions",
    metadata,
    Column("id", String(40), primary_key=True),
    Column("scene", String(64), nullable=False),
    Column("featureset_id", String(40), nullable=False),
    Column("params", Text, nullable=False),
    Column("offset_x", Float(53), nullable=False, default=0.0),
    Column("offset_y", Float(53), nullable=False, default=0.0),
    Column("version", Integer, nullable=False, default=0),
    Column("stats", LargeBinary, nullable=False),
    Column("n_batches", Integer, nullable=False, default=0),
    Column("n_samples", BigInteger, nullable=False, default=0),
    Column("created_at", String(32), nullable=False),
    Column("updated_at", String(32), nullable=False),
)

ledger = Table(
    "ledger",
    metadata,
    Column(
        "mission_id", String(40), ForeignKey("missions.id", ondelete="CASCADE"), primary_key=True
    ),
    Column("cell", BigInteger, primary_key=True),
    Column("bucket", BigInteger, nullable=False),
    Column("sum_y", Float(53), nullable=False),
    Column("count", BigInteger, nullable=False),
)

batches = Table(
    "batches",
    metadata,
    Column(
        "mission_id", String(40), ForeignKey("missions.id", ondelete="CASCADE"), primary_key=True
    ),
    Column("batch_id", String(128), primary_key=True),
    Column("version", Integer, nullable=False),
    Column("counts", Text, nullable=False),
    Column("applied_at", String(32), nullable=False),
    Column("vehicle_x", Float(53), nullable=True),
    Column("vehicle_y", Float(53), nullable=True),
)

snapshots = Table(
    "snapshots",
    metadata,
    Column("id", String(40), primary_key=True),
    Column("mission_id", String(40), nullable=False),
    Column("version", Integer, nullable=False),
    Column("featureset_id", String(40), nullable=False),
    Column("model", LargeBinary, nullable=False),
    Column("created_at", String(32), nullable=False),
)
