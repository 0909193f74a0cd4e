"""The FastAPI application: settings, services, middleware, routers, error table."""

from __future__ import annotations

import gc
import logging
import time
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

import anyio
import anyio.to_thread
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from threadpoolctl import threadpool_limits

from api.errors import register_error_handlers
from api.metrics import BodyLimitMiddleware, LatencyMiddleware, Metrics
from api.routes import analysis, health, jobs, missions, scenes, tiles, viewer
from api.routes.missions import SamplesIn
from api.settings import Settings
from mollsvc.service.missions import MissionService
from mollsvc.service.scenes import register_sample_scene, warm_feature_blocks
from mollsvc.service.tiles import TileService
from tiles.colormaps import UnknownColormap
from tiles.kernels import load_kernels
from tiles.web import TileOutsideTMS, UnsupportedTMS
from workers.queue import JobQueue, UnknownJobKind
from workers.records import JobNotFound

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app on `settings` (default: read from the environment)."""
    settings = settings or Settings()
    threadpool_limits(settings.blas_threads, user_api="blas")
    service = MissionService.open(
        settings.data_dir, settings.database_url, settings.cache_mb * 1024 * 1024
    )
    if settings.register_sample:
        register_sample_scene(service.scenes)
    queue = JobQueue(settings, service)
    tile_service = TileService(service, settings.tile_cache_mb * 1024 * 1024)
    metrics = Metrics({"blocks": service.scenes.cache.stats, "tiles": tile_service.encoded.stats})

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        anyio.to_thread.current_default_thread_limiter().total_tokens = settings.request_threads
        load_kernels()
        started = time.perf_counter()
        warmed = warm_feature_blocks(service.scenes, settings.warm_mb * 1024 * 1024)
        if warmed:
            log.info(
                "feature blocks of %s read into the cache in %.2f s",
                ", ".join(warmed),
                time.perf_counter() - started,
            )
        # the objects made so far (modules, settings, caches' keys…) live as long as the
        # process: frozen, a full collection no longer walks them, which held the GIL, and
        # so every request, for 130–290 ms a time under the vehicle load
        gc.collect()
        gc.freeze()
        if settings.embedded_worker:
            queue.start_embedded()
        bridge = None
        if settings.zenoh:
            from api.zenoh_bridge import ZenohBridge

            bridge = ZenohBridge(app, settings)
            bridge.start()
        yield
        if bridge is not None:
            bridge.stop()
        queue.stop()

    app = FastAPI(
        title="mollsvc",
        summary="Online self-supervised traversal-cost learning from overhead imagery",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.service = service
    app.state.jobs = queue
    app.state.metrics = metrics
    app.state.tiles = tile_service
    app.state.ingest_limiter = anyio.CapacityLimiter(settings.ingest_threads)
    # tiles render on a pool of their own: the other requests wait on the event loop, and a
    # hop to an executor costs a third of anyio's (33 against 77 µs of CPU); made with the
    # app (routes need it without a lifespan too), its idle threads end with the process
    app.state.render_pool = ThreadPoolExecutor(
        settings.tile_render_threads, thread_name_prefix="tile-render"
    )
    for router in (
        health.router,
        scenes.router,
        missions.router,
        tiles.router,
        jobs.router,
        analysis.router,
        viewer.router,
    ):
        app.include_router(router)
    viewer.mount_static(app)
    register_error_handlers(
        app,
        {
            JobNotFound: 404,
            UnknownJobKind: 422,
            TileOutsideTMS: 404,
            UnsupportedTMS: 404,
            UnknownColormap: 404,
        },
    )
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type", "If-None-Match"],
            expose_headers=["ETag", "X-Transform", "X-CRS", "X-Model-Version"],
        )
    app.add_middleware(LatencyMiddleware, metrics=metrics)
    _document_body_models(app)
    return app


def _document_body_models(app: FastAPI) -> None:
    """Add the models of bodies that routes parse themselves (JSON or .npy) to the OpenAPI
    components, where their requestBody references point."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            document = build()
            schemas = document.setdefault("components", {}).setdefault("schemas", {})
            body = SamplesIn.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(body.pop("$defs", {}))
            schemas["SamplesIn"] = body
        return app.openapi_schema

    app.openapi = openapi
