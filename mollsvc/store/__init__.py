"""Persistence of missions with SQLAlchemy Core: SQLite (WAL) by default, else PostgreSQL."""

from mollsvc.store.missions import MissionRecord, MissionStore, MissionTransaction

__all__ = ["MissionRecord", "MissionStore", "MissionTransaction"]
