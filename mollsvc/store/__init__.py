"""Persistence of missions with SQLAlchemy Core: SQLite (WAL) by default, else PostgreSQL."""

from mollsvc.store.missions import MissionRecord, MissionStore, MissionTransaction, engine_for

__all__ = ["MissionRecord", "MissionStore", "MissionTransaction", "engine_for"]
