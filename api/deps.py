"""Shared route dependencies: the service objects held by the app (`async def`: they only
read app state, so they run on the event loop)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from api.metrics import Metrics
from api.settings import Settings
from mollsvc.service.missions import MissionService
from workers.queue import JobQueue


async def _service(request: Request) -> MissionService:
    return request.app.state.service


async def _jobs(request: Request) -> JobQueue:
    return request.app.state.jobs


async def _settings(request: Request) -> Settings:
    return request.app.state.settings


async def _metrics(request: Request) -> Metrics:
    return request.app.state.metrics


ServiceDep = Annotated[MissionService, Depends(_service)]
JobsDep = Annotated[JobQueue, Depends(_jobs)]
SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[Metrics, Depends(_metrics)]
