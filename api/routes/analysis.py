"""Long work on missions as jobs (202 + the job record; poll `GET /jobs/{id}`):
alignment search, cost-map export, feature selection, route costing; applying an
alignment offset (immediate: relearns the ledger, returns the mission); uploading cost
rasters to cost routes on."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, UploadFile
from pydantic import BaseModel, Field

from api.auth import Caller, caller, require_admin, require_reader
from api.deps import JobsDep, ServiceDep
from api.errors import ERROR_RESPONSES
from mollsvc.errors import InvalidParameters
from mollsvc.service.routes import store_cost_raster

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES)


class AlignmentIn(BaseModel):
    """The shift grid searched: ±extent_m in east and north, every step_m (default: the
    feature resolution, i.e. one cell); the model that scores a shift (auto: pooled where
    the features have mixture memberships, else linear)."""

    extent_m: float = Field(6.3, gt=0, le=100)
    step_m: float | None = Field(None, gt=0, le=50)
    method: Literal["auto", "runs", "fft", "gather"] = "auto"
    model: Literal["auto", "linear", "pooled"] = "auto"


class OffsetIn(BaseModel):
    """An alignment offset (east, north metres) to apply, or the id of a done alignment
    job whose refined best shift to apply."""

    offset_x: float | None = Field(None, ge=-1000, le=1000)
    offset_y: float | None = Field(None, ge=-1000, le=1000)
    job: str | None = None


class ExportIn(BaseModel):
    band_rows: int = Field(2048, ge=512, le=65536)


class SelectionIn(BaseModel):
    create_mission: bool = False


class RoutesIn(BaseModel):
    """Waypoints: GeoJSON in lon/lat (a LineString or MultiPoint, a Feature, or a
    FeatureCollection with one route per feature; Points = one route in order), or
    {"coordinates": [[x, y], …]} / {"routes": [[[x, y], …], …]} in `crs` (default: the
    cost grid's). Costs: a mission's prior (risk z plans on exp(μ + zσ_p); default_cost
    where not confident) or an uploaded cost raster (`POST /cost-rasters`)."""

    waypoints: dict
    crs: str | None = None
    mission: str | None = None
    cost_raster: str | None = None
    risk: float = Field(0.0, ge=-5, le=5)
    default_cost: float = Field(1000.0, gt=0)
    connectivity: Literal[8, 16] = 8
    margin_m: float = Field(100.0, gt=0, le=10_000)
    cost_to_go: bool = False


@router.post("/missions/{mission}/alignment", status_code=202)
def post_alignment(
    mission: str,
    body: AlignmentIn,
    jobs: JobsDep,
    _: Annotated[Caller, Depends(require_reader)],
) -> dict:
    """Search the misregistration between imagery and vehicle positions: the evidence of the
    mission's ledger under every shift. Result: best shift (east, north m), gain over zero
    shift (nats), the surface (JSON, and files evidence.tif / evidence.png)."""
    return jobs.submit("alignment", {"mission": mission, **body.model_dump()})


@router.post("/missions/{mission}/alignment/apply")
def post_alignment_apply(
    mission: str,
    body: OffsetIn,
    service: ServiceDep,
    jobs: JobsDep,
    _: Annotated[Caller, Depends(require_admin)],
) -> dict:
    """Set the mission's offset and relearn its ledger under it (a new model version)."""
    if body.job is not None:
        record = jobs.get(body.job)
        if record["kind"] != "alignment" or record["state"] != "done":
            raise InvalidParameters(f"job {body.job} is not a done alignment job")
        if record["params"]["mission"] != mission:
            raise InvalidParameters(f"job {body.job} searched another mission")
        offset = record["result"]["best_offset_m"]
    elif body.offset_x is not None and body.offset_y is not None:
        offset = [body.offset_x, body.offset_y]
    else:
        raise InvalidParameters("give offset_x and offset_y (metres), or job")
    return service.apply_offset(mission, float(offset[0]), float(offset[1]))


@router.post("/routes", status_code=202)
def post_routes(
    body: RoutesIn,
    jobs: JobsDep,
    who: Annotated[Caller, Depends(caller)],
) -> dict:
    """Cost routes a priori: one least-cost leg between consecutive waypoints (legs run in
    parallel on the workers). Result: a GeoJSON FeatureCollection, one LineString per leg
    with cost, length_m and time_s, and totals; with cost_to_go, each leg's accumulated
    cost from its start over its planning crop as a GeoTIFF (`files`)."""
    if who.role == "vehicle" and body.mission != who.mission:
        raise HTTPException(403, "a vehicle token costs routes on its own mission only")
    return jobs.submit("routes", body.model_dump())


@router.post("/cost-rasters", status_code=201)
def post_cost_raster(
    service: ServiceDep,
    _: Annotated[Caller, Depends(require_reader)],
    cost: UploadFile,
) -> dict:
    """Upload a single-band cost GeoTIFF (projected CRS, square cells; nodata, NaN and
    values ≤ 0 impassable) to cost routes on; returns its id."""
    with tempfile.NamedTemporaryFile(suffix=".tif") as tmp:
        shutil.copyfileobj(cost.file, tmp)
        tmp.flush()
        return store_cost_raster(service, Path(tmp.name))


@router.post("/missions/{mission}/exports/costmap", status_code=202)
def post_costmap_export(
    mission: str,
    body: ExportIn,
    jobs: JobsDep,
    _: Annotated[Caller, Depends(require_reader)],
) -> dict:
    """The whole scene's prior as a COG (bands cost, sigma, confidence), predicted in row
    bands of `band_rows` on the workers; download it at `GET /jobs/{id}/files/costmap.tif`."""
    return jobs.submit("costmap-export", {"mission": mission, **body.model_dump()})


@router.post("/missions/{mission}/feature-selection", status_code=202)
def post_feature_selection(
    mission: str,
    body: SelectionIn,
    jobs: JobsDep,
    who: Annotated[Caller, Depends(require_reader)],
) -> dict:
    """ARD on the mission's statistics: kept and dropped features, per-feature prior
    precision; with create_mission (admin) also a new mission using only the kept ones."""
    if body.create_mission and who.role != "admin":
        raise HTTPException(403, "creating a mission needs the admin role")
    return jobs.submit("feature-selection", {"mission": mission, **body.model_dump()})
