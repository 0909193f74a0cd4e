"""Missions: create and read, push perception samples, pull the vehicle's prior patch."""

from __future__ import annotations

import io
import tempfile
from pathlib import Path
from typing import Annotated, Literal

import anyio.to_thread
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from pydantic import BaseModel, Field
from rasterio.windows import Window
from starlette.background import BackgroundTask

from api.auth import Caller, caller, require_admin, require_mission_reader, require_mission_writer
from api.deps import MetricsDep, ServiceDep, SettingsDep
from api.errors import ERROR_RESPONSES
from api.patches import NPY_MEDIA, encode_patch
from mollsvc.errors import InvalidSamples
from mollsvc.service.missions import Hyperparameters, IngestResult, SampleBatch
from mollsvc.service.predictions import write_prediction_tif

router = APIRouter(tags=["missions"], responses=ERROR_RESPONSES)

MAX_SAMPLES = 100_000


class MissionIn(BaseModel):
    scene: str
    feature_set: str | None = Field(None, description="feature set id (default: the scene's)")
    hyperparameters: Hyperparameters = Field(default_factory=Hyperparameters)


class Point(BaseModel):
    x: float
    y: float


class SamplesIn(BaseModel):
    """A batch of perception estimates; rows [x, y, cost, range_m] in `crs`."""

    batch_id: str = Field(min_length=1, max_length=128)
    vehicle: Point | None = None
    crs: str | None = None
    samples: list[tuple[float, float, float, float]] = Field(max_length=MAX_SAMPLES)


@router.post("/missions", status_code=201)
def create_mission(
    body: MissionIn, service: ServiceDep, _: Annotated[Caller, Depends(require_admin)]
) -> dict:
    """Create a mission on a scene (admin); returns its summary with the id."""
    record = service.create_mission(body.scene, body.hyperparameters, body.feature_set)
    return service.summary(record.id)


@router.get("/missions")
def list_missions(service: ServiceDep, who: Annotated[Caller, Depends(caller)]) -> list:
    """Mission ids, oldest first (a vehicle token sees its own mission only)."""
    ids = service.missions.ids()
    return [m for m in ids if m == who.mission] if who.role == "vehicle" else ids


@router.get("/missions/{mission}")
def get_mission(
    mission: str, service: ServiceDep, _: Annotated[Caller, Depends(require_mission_reader)]
) -> dict:
    """Model version, examples, hyperparameters, offset, evidence, weights."""
    return service.summary(mission)


@router.post(
    "/missions/{mission}/samples",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/SamplesIn"}},
                NPY_MEDIA: {"schema": {"type": "string", "format": "binary"}},
            },
        },
        "parameters": [
            {
                "name": "batch_id",
                "in": "query",
                "required": False,
                "schema": {"type": "string"},
                "description": "batch id (binary form)",
            },
            {"name": "crs", "in": "query", "required": False, "schema": {"type": "string"}},
            {
                "name": "vehicle_x",
                "in": "query",
                "required": False,
                "schema": {"type": "number"},
                "description": "vehicle position x in crs (binary form; with vehicle_y)",
            },
            {"name": "vehicle_y", "in": "query", "required": False, "schema": {"type": "number"}},
        ],
    },
)
async def post_samples(
    mission: str,
    request: Request,
    service: ServiceDep,
    metrics: MetricsDep,
    _: Annotated[Caller, Depends(require_mission_writer)],
) -> dict:
    """Push a batch (JSON, or `application/x-npy`: an (n, 4) float array of
    [x, y, cost, range_m] rows with `batch_id`, `crs` and optionally `vehicle_x`,
    `vehicle_y` in the query). Idempotent on
    batch_id; returns the ledger counts and the new model version."""
    body = await request.body()
    kind = request.headers.get("content-type", "").split(";")[0].strip()
    if kind not in (NPY_MEDIA, "application/json", ""):
        return JSONResponse(
            {"detail": f"unsupported content type {kind!r}; send application/json or {NPY_MEDIA}"},
            status_code=415,
        )

    def ingest() -> IngestResult:
        return service.ingest(mission, lambda: _batch(body, kind, request.query_params))

    # parsing and ingest on their own threads: a batch waiting for its commit holds neither
    # the event loop nor one of the threads that serve patches and tiles; parsing and
    # preparing (GIL-bound) take one of the service's few preparing slots, and pause
    # while patches are computed (`MissionService.precedence`)
    result = await anyio.to_thread.run_sync(ingest, limiter=request.app.state.ingest_limiter)
    if not result.duplicate:
        metrics.samples.labels(mission).inc(result.received)
    metrics.model_version.labels(mission).set(result.model_version)
    return result.to_dict()


def _batch(body: bytes, kind: str, query) -> SampleBatch:
    """The batch of a request body: JSON (`SamplesIn`), or an .npy (n, 4) array with the
    batch id, CRS and vehicle position in the query."""
    if kind == NPY_MEDIA:
        batch_id = query.get("batch_id")
        if not batch_id:
            raise InvalidSamples("the binary form needs ?batch_id=… in the query")
        try:
            rows = np.load(io.BytesIO(body), allow_pickle=False)
        except Exception:
            rows = None
        if not isinstance(rows, np.ndarray):
            raise InvalidSamples("body is not a .npy array (np.save format; not .npz)")
        if rows.ndim != 2 or rows.shape[1] != 4 or rows.dtype.kind not in "fiu":
            raise InvalidSamples(f"need an (n, 4) numeric array, got {rows.shape} {rows.dtype}")
        if len(rows) > MAX_SAMPLES:
            raise InvalidSamples(f"{len(rows)} samples; at most {MAX_SAMPLES} per batch")
        return SampleBatch.from_rows(batch_id, rows, query.get("crs"), _vehicle(query))
    try:
        parsed = SamplesIn.model_validate_json(body)
    except ValueError as exc:
        raise InvalidSamples(_first_error(exc)) from None
    vehicle = (parsed.vehicle.x, parsed.vehicle.y) if parsed.vehicle else None
    return SampleBatch.from_rows(
        parsed.batch_id, parsed.samples or np.empty((0, 4)), parsed.crs, vehicle
    )


def _vehicle(query) -> tuple[float, float] | None:
    """The binary form's optional vehicle position (vehicle_x, vehicle_y in the query)."""
    if "vehicle_x" not in query and "vehicle_y" not in query:
        return None
    try:
        return float(query["vehicle_x"]), float(query["vehicle_y"])
    except (KeyError, ValueError):
        raise InvalidSamples("vehicle_x and vehicle_y must both be numbers") from None


def _first_error(exc: ValueError) -> str:
    errors = getattr(exc, "errors", lambda: [])()
    if errors:
        e = errors[0]
        where = ".".join(str(p) for p in e.get("loc", ()))
        return f"invalid samples body at {where or 'top level'}: {e.get('msg')}"
    return f"invalid samples body: {exc}"


@router.get(
    "/missions/{mission}/prior",
    response_class=Response,
    responses={
        200: {
            "description": "the patch (by format)",
            "content": {"application/x-npy": {}, "image/tiff": {}, "application/json": {}},
        }
    },
)
def get_prior(
    mission: str,
    service: ServiceDep,
    settings: SettingsDep,
    _: Annotated[Caller, Depends(require_mission_reader)],
    x: Annotated[float, Query(description="x (easting or longitude) in `crs`")],
    y: Annotated[float, Query(description="y (northing or latitude) in `crs`")],
    radius: Annotated[float, Query(gt=0, description="metres")] = 75.0,
    crs: Annotated[str | None, Query(description="CRS of x, y (default: the scene's)")] = None,
    format: Annotated[Literal["npy", "tif", "json"], Query()] = "npy",
    scale: Annotated[
        Literal["cost", "occupancy", "nav2"],
        Query(description="cost (float), or integer planner scales (see README)"),
    ] = "cost",
    step: Annotated[
        int,
        Query(
            ge=1,
            description="scene cells per pixel along each axis: a coarse patch, each pixel the "
            "prediction at its block's cell (step // 2, step // 2); radius up to step × the "
            "widest full-resolution patch",
        ),
    ] = 1,
) -> Response:
    """The vehicle's patch on the scene grid around (x, y): cost, σ_p and confidence.

    npy: one float16 array (3, rows, cols) = [cost, sigma, confident] (NaN: no data); with
    scale=occupancy|nav2 one integer array (rows, cols). Headers X-Transform (GDAL
    geotransform, scene CRS), X-CRS, X-Model-Version. tif: georeferenced bands.
    """
    body, media, headers = encode_patch(
        service, settings, mission, x, y, radius, crs, format, scale, step
    )
    return Response(body, media_type=media, headers=headers)


@router.get(
    "/missions/{mission}/costmap.tif",
    response_class=FileResponse,
    responses={200: {"description": "COG: cost, sigma, confidence", "content": {"image/tiff": {}}}},
)
def get_costmap(
    mission: str, service: ServiceDep, _: Annotated[Caller, Depends(require_mission_reader)]
) -> FileResponse:
    """The whole scene's prior as a COG: bands cost, sigma, confidence (float32, NaN = none)."""
    record = service.mission(mission)
    grid = service.scenes.open(record.scene).grid
    tmp = Path(tempfile.mkdtemp(prefix="costmap-"))
    path = write_prediction_tif(
        service,
        mission,
        Window(0, 0, grid.width, grid.height),
        tmp / f"{mission}-v{record.version}.tif",
    )
    return FileResponse(
        path,
        media_type="image/tiff",
        filename=path.name,
        background=BackgroundTask(lambda: (path.unlink(missing_ok=True), tmp.rmdir())),
    )


@router.get("/missions/{mission}/track.geojson")
def get_track(
    mission: str, service: ServiceDep, _: Annotated[Caller, Depends(require_mission_reader)]
) -> dict:
    """The vehicle track (RFC 7946 LineString, lon/lat) from the batches' vehicle positions."""
    return service.track_geojson(mission)


@router.get("/missions/{mission}/examples.geojson")
def get_examples(
    mission: str,
    service: ServiceDep,
    _: Annotated[Caller, Depends(require_mission_reader)],
    limit: Annotated[int, Query(ge=1, le=50_000)] = 5000,
) -> dict:
    """Training examples as Points (lon/lat) with their ln cost; subsampled to `limit`."""
    return service.examples_geojson(mission, limit)
