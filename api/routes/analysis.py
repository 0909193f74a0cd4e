"""Long work on missions as jobs (202 + the job record; poll `GET /jobs/{id}`):
alignment search, cost-map export, feature selection, route costing; and applying an
alignment offset (immediate: relearns the ledger, returns the mission)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException
from pydantic import BaseModel, Field

from api.auth import Caller, require_admin, require_reader
from api.deps import JobsDep, ServiceDep
from api.errors import ERROR_RESPONSES
from mollsvc.errors import InvalidParameters

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES)


class AlignmentIn(BaseModel):
    """The shift grid searched: ±extent_m in east and north, every step_m (default: the
    feature resolution, i.e. one cell)."""

    extent_m: float = Field(6.3, gt=0, le=100)
    step_m: float | None = Field(None, gt=0, le=50)
    method: Literal["auto", "gather", "fft"] = "auto"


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
