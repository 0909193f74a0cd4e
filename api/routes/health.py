"""Liveness and Prometheus metrics."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from api.auth import Caller, require_reader
from api.deps import MetricsDep, ServiceDep
from api.errors import ERROR_RESPONSES

router = APIRouter(tags=["health"], responses=ERROR_RESPONSES)


@router.get("/healthz")
def healthz(service: ServiceDep) -> dict:
    """Liveness: the data directory and the mission store answer."""
    service.missions.ids()
    return {"status": "ok", "scenes": len(service.scenes.names())}


@router.get("/metrics", response_class=Response)
def metrics(metrics: MetricsDep, _: Annotated[Caller, Depends(require_reader)]) -> Response:
    """Prometheus text: request latency histograms, cache hit rates, samples, model versions."""
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
