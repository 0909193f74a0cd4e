"""Scenes: upload imagery and elevation (ingest runs as a job), list, describe."""

from __future__ import annotations

import shutil
import uuid
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Depends, Form, UploadFile
from rasterio.crs import CRS

from api.auth import Caller, require_admin, require_reader
from api.deps import JobsDep, ServiceDep
from api.errors import ERROR_RESPONSES
from mollsvc.errors import InvalidInput, SceneExists
from mollsvc.service.scenes import scene_summary
from tiles.ingest import AssignedGeoref, InputRaster, plan_inputs
from tiles.store import check_scene_name

router = APIRouter(tags=["scenes"], responses=ERROR_RESPONSES)

UPLOAD_KINDS = ("image", "bw", "dem", "dsm", "dtm")


@router.get("/scenes")
def list_scenes(service: ServiceDep, _: Annotated[Caller, Depends(require_reader)]) -> list:
    return service.scenes.names()


@router.get("/scenes/{scene}")
def get_scene(
    scene: str, service: ServiceDep, _: Annotated[Caller, Depends(require_reader)]
) -> dict:
    """Grid, bounds, georeference, layers, feature sets and their ranges, cache stats."""
    return scene_summary(service.scenes, scene)


@router.post("/scenes", status_code=202)
def post_scene(
    service: ServiceDep,
    jobs: JobsDep,
    _: Annotated[Caller, Depends(require_admin)],
    name: Annotated[str, Form()],
    image: UploadFile | None = None,
    bw: UploadFile | None = None,
    dem: UploadFile | None = None,
    dsm: UploadFile | None = None,
    dtm: UploadFile | None = None,
    resolution: Annotated[float | None, Form(gt=0)] = None,
    crs: Annotated[str | None, Form()] = None,
    pixel_size: Annotated[float | None, Form(gt=0)] = None,
    origin_x: Annotated[float | None, Form()] = None,
    origin_y: Annotated[float | None, Form()] = None,
) -> dict:
    """Upload GeoTIFF/JPEG/PNG rasters as multipart parts image, bw, dem, dsm, dtm; the
    ingest (alignment, COGs, features) runs as a job: poll `GET /jobs/{id}`."""
    check_scene_name(name)
    if service.scenes.exists(name):
        raise SceneExists(f"scene {name!r} already exists")
    files = {k: f for k, f in zip(UPLOAD_KINDS, (image, bw, dem, dsm, dtm), strict=True) if f}
    if not files:
        raise InvalidInput(
            "upload at least one raster: imagery (image, bw) or elevation (dem, dsm, dtm)"
        )
    scene_crs = None
    if crs is not None:
        try:
            scene_crs = CRS.from_user_input(crs)
        except ValueError:
            raise InvalidInput(f"unknown CRS {crs!r}; give e.g. EPSG:32610") from None
    assigned = None
    if pixel_size is not None or origin_x is not None or origin_y is not None:
        if None in (pixel_size, origin_x, origin_y) or scene_crs is None:
            raise InvalidInput("an assigned grid needs pixel_size, origin_x, origin_y and crs")
        assigned = AssignedGeoref(scene_crs, pixel_size, (origin_x, origin_y))
    folder = service.scenes.data_dir / "uploads" / uuid.uuid4().hex
    folder.mkdir(parents=True)
    inputs = []
    for kind, upload in files.items():
        path = folder / f"{kind}{Path(upload.filename or '').suffix[:8]}"
        with open(path, "wb") as out:
            shutil.copyfileobj(upload.file, out)
        inputs.append(InputRaster(kind, path))
    try:
        plan_inputs(inputs, resolution, scene_crs, assigned)
    except InvalidInput:
        shutil.rmtree(folder, ignore_errors=True)
        raise

    params = {
        "name": name,
        "inputs": [[r.kind, str(r.path)] for r in inputs],
        "resolution": resolution,
        "crs": scene_crs.to_string() if scene_crs else None,
        "assigned": None
        if assigned is None
        else {
            "crs": scene_crs.to_string(),
            "pixel_size": pixel_size,
            "origin": [origin_x, origin_y],
        },
        "cleanup": str(folder),
    }
    return jobs.submit("scene-ingest", params)
