"""The map viewer at /map: a static page using Leaflet from the installed xstatic-leaflet."""

from __future__ import annotations

from pathlib import Path

import xstatic.pkg.leaflet
from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parent.parent / "static"

router = APIRouter(tags=["viewer"])


@router.get("/map", include_in_schema=False)
def map_page() -> FileResponse:
    return FileResponse(STATIC / "map.html", media_type="text/html")


@router.get("/", include_in_schema=False)
def root() -> RedirectResponse:
    return RedirectResponse("/map")


def mount_static(app: FastAPI) -> None:
    """Serve our static files at /static and Leaflet at /static/leaflet (no CDN)."""
    app.mount("/static/leaflet", StaticFiles(directory=xstatic.pkg.leaflet.BASE_DIR), "leaflet")
    app.mount("/static", StaticFiles(directory=STATIC), "static")
