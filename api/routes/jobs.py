"""Background jobs: state, progress, result."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends

from api.auth import Caller, require_reader
from api.deps import JobsDep
from api.errors import ERROR_RESPONSES

router = APIRouter(tags=["jobs"], responses=ERROR_RESPONSES)


@router.get("/jobs/{job_id}")
def get_job(job_id: str, jobs: JobsDep, _: Annotated[Caller, Depends(require_reader)]) -> dict:
    """State (queued, running, done, failed), progress 0–1 with a message, result or error."""
    return jobs.get(job_id)
