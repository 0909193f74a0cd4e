"""Server settings, read once from the environment (prefix MOLLSVC_) or given explicitly.

Tokens are a JSON object in MOLLSVC_TOKENS mapping a bearer token to its grant, e.g.
{"s3cret": {"role": "admin"}, "v3h": {"role": "vehicle", "mission": "m0123abcd4567"}}.
Roles: admin (everything), analyst (reads everything), vehicle (pushes samples to and reads
its own mission only). With no tokens every request is admin, and the server binds to
loopback only.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field
from pydantic_settings import SettingsConfigDict

from mollsvc.service.patches import MAX_PATCH_RADIUS_PX
from workers.settings import WorkerSettings


class Grant(BaseModel):
    role: Literal["admin", "analyst", "vehicle"]
    mission: str | None = None


class Settings(WorkerSettings):
    """Every setting of the server; env var MOLLSVC_<NAME> (e.g. MOLLSVC_DATA_DIR). The
    storage and queue settings are those of `WorkerSettings`."""

    model_config = SettingsConfigDict(env_prefix="MOLLSVC_", extra="ignore")
    host: str = "127.0.0.1"
    port: int = 8000
    tokens: dict[str, Grant] = Field(default_factory=dict)
    cors_origins: list[str] = Field(default_factory=list)
    max_body_bytes: int = 16 * 1024 * 1024
    # the widest prior patch, in its pixels from the centre (`prior_patch`)
    max_patch_radius_px: int = MAX_PATCH_RADIUS_PX
    max_json_patch_radius_m: float = 40.0
    tile_cache_mb: int = 64
    # threads of the tile render pool (other renders wait): more than the cores only contend
    # for the GIL
    tile_render_threads: int = 2
    register_sample: bool = True
    # feature blocks read into the paging cache at start-up, newest scenes first (MiB; the
    # scenes whose blocks fit in all): vehicles' first patches then decode nothing
    warm_mb: int = 128
    # the server runs requests in parallel threads; multi-threaded BLAS on the small
    # per-tile products only contends with them (measured 4x slower per tile)
    blas_threads: int = 1
    # threads serving blocking requests (each thread grows its own malloc arena: fewer
    # threads keep memory flat; 2 cores are busy with far fewer than the default 40)
    request_threads: int = 8
    # threads parsing and ingesting sample batches, apart from those above: batches wait
    # there for their group commit, so one per vehicle sending at once
    ingest_threads: int = 16
    zenoh: bool = False
    zenoh_listen: list[str] = Field(default_factory=lambda: ["tcp/127.0.0.1:7447"])
    zenoh_connect: list[str] = Field(default_factory=list)
