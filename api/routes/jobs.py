"""Background jobs: state, progress, result, the files they wrote."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query
from fastapi.responses import FileResponse

from api.auth import Caller, require_reader
from api.deps import JobsDep
from api.errors import ERROR_RESPONSES

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES)


@router.get("/jobs")
def list_jobs(
    jobs: JobsDep,
    _: Annotated[Caller, Depends(require_reader)],
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    kind: str | None = None,
) -> list[dict]:
    """The most recent jobs first (optionally of one kind)."""
    return jobs.store.list(limit, kind)


@router.get("/jobs/{job_id}")
def get_job(job_id: str, jobs: JobsDep, _: Annotated[Caller, Depends(require_reader)]) -> dict:
    """State (queued, running, done, failed), progress 0–1 with a message, attempts, result
    or error, timings (queued_s, running_s)."""
    return jobs.get(job_id)


@router.get(
    "/jobs/{job_id}/files/{name}",
    response_class=FileResponse,
    responses={200: {"description": "a file the job wrote (its result lists them)"}},
)
def get_job_file(
    job_id: str, name: str, jobs: JobsDep, _: Annotated[Caller, Depends(require_reader)]
) -> FileResponse:
    """A file named in a done job's `result.files` (e.g. costmap.tif, evidence.png)."""
    path, media = jobs.file(job_id, name)
    return FileResponse(path, media_type=media, filename=f"{job_id}-{name}")
