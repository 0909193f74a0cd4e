"""Map tiles (PNG, NPY, GeoTIFF) of scenes and missions, TileJSON, WMTS, legends.

Tiles carry a strong ETag of (layer, model version, tile, format, style): If-None-Match
answers 304 without rendering. In-bounds tiles without data are 200 transparent; z/x/y
outside the tile matrix set are 404 with Cache-Control: no-store.
"""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import Response

from api.auth import Caller, require_mission_reader, require_reader
from api.deps import ServiceDep
from api.errors import ERROR_RESPONSES
from mollsvc.service.tiles import FORMATS, MISSION_LAYERS, TileRequest, TileService
from tiles.colormaps import legend_png
from tiles.web import WEB_MERCATOR_ID, tilejson, tms_for, wmts_capabilities

router = APIRouter(tags=["tiles"], responses=ERROR_RESPONSES)

CACHE_CONTROL = "public, max-age=60"


async def _tiles(request: Request) -> TileService:
    return request.app.state.tiles


TilesDep = Annotated[TileService, Depends(_tiles)]


async def _answer(request: Request, tiles: TileService, req: TileRequest) -> Response:
    """304s and tiles already encoded are answered on the event loop; a store query goes to
    a worker thread, a render to the render pool (`tile_render_threads` threads; the others
    wait on the event loop, not in a thread)."""
    found = tiles.lookup(req, query=False)
    if found is None:
        found = await run_in_threadpool(tiles.lookup, req)
    etag, record = found
    headers = {"ETag": etag, "Cache-Control": CACHE_CONTROL}
    if _matches(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    body = tiles.cached_bytes(etag)
    if body is None:
        loop = asyncio.get_running_loop()
        pool = request.app.state.render_pool
        body = await loop.run_in_executor(pool, tiles.tile_bytes, req, etag, record)
    return Response(body, media_type=FORMATS[req.fmt], headers=headers)


TILE_CONTENT = {
    200: {
        "description": "the tile (png, npy or tif by the path's extension)",
        "content": {"image/png": {}, "application/x-npy": {}, "image/tiff": {}},
    },
    304: {"description": "not modified (If-None-Match matched the ETag)"},
}


@router.get(
    "/scenes/{scene}/tiles/{tms}/{z}/{x}/{y}.{fmt}",
    response_class=Response,
    responses=TILE_CONTENT,
)
async def scene_tile(
    request: Request,
    scene: str,
    tms: str,
    z: int,
    x: int,
    y: int,
    fmt: str,
    tiles: TilesDep,
    _: Annotated[Caller, Depends(require_reader)],
    layer: Annotated[str, Query(description="image, bw, or a feature name")] = "image",
    style: Annotated[str, Query(description="colour map for features")] = "",
) -> Response:
    """A tile of a scene layer: imagery (RGBA PNG) or one feature (colour map)."""
    req = TileRequest("scene", scene, layer, tms, z, x, y, fmt, style)
    return await _answer(request, tiles, req)


@router.get(
    "/missions/{mission}/tiles/{tms}/{z}/{x}/{y}.{fmt}",
    response_class=Response,
    responses=TILE_CONTENT,
)
async def mission_tile(
    request: Request,
    mission: str,
    tms: str,
    z: int,
    x: int,
    y: int,
    fmt: str,
    tiles: TilesDep,
    _: Annotated[Caller, Depends(require_mission_reader)],
    layer: Annotated[str, Query(description="cost, sigma or confidence")] = "cost",
    style: Annotated[str, Query(description="colour map (default: the layer's)")] = "",
) -> Response:
    """A tile of the mission's prior: cost (distance ratio; PNG on a log colour scale),
    sigma (σ_p, ln cost) or confidence (1/0)."""
    req = TileRequest("mission", mission, layer, tms, z, x, y, fmt, style)
    return await _answer(request, tiles, req)


def _matches(if_none_match: str | None, etag: str) -> bool:
    """If-None-Match semantics (RFC 9110): `*`, or any listed tag, weak or strong."""
    if not if_none_match:
        return False
    tags = {t.strip().removeprefix("W/") for t in if_none_match.split(",")}
    return "*" in tags or etag in tags


def _base(request: Request) -> str:
    return str(request.base_url).rstrip("/")


@router.get("/missions/{mission}/tilejson.json")
def mission_tilejson(
    request: Request,
    mission: str,
    service: ServiceDep,
    _: Annotated[Caller, Depends(require_mission_reader)],
    layer: Annotated[str, Query()] = "cost",
) -> dict:
    """TileJSON 3.0.0 of a mission layer (WebMercatorQuad PNG tiles)."""
    record = service.mission(mission)
    grid = service.scenes.open(record.scene).grid
    url = (
        f"{_base(request)}/missions/{mission}/tiles/{WEB_MERCATOR_ID}/{{z}}/{{x}}/{{y}}.png"
        f"?layer={layer}"
    )
    return tilejson(f"{mission} {layer}", url, grid, tms_for(WEB_MERCATOR_ID, grid))


@router.get("/scenes/{scene}/tilejson.json")
def scene_tilejson(
    request: Request,
    scene: str,
    service: ServiceDep,
    _: Annotated[Caller, Depends(require_reader)],
    layer: Annotated[str, Query()] = "image",
) -> dict:
    """TileJSON 3.0.0 of a scene layer (WebMercatorQuad PNG tiles)."""
    grid = service.scenes.open(scene).grid
    url = (
        f"{_base(request)}/scenes/{scene}/tiles/{WEB_MERCATOR_ID}/{{z}}/{{x}}/{{y}}.png"
        f"?layer={layer}"
    )
    return tilejson(f"{scene} {layer}", url, grid, tms_for(WEB_MERCATOR_ID, grid))


@router.get(
    "/missions/{mission}/WMTSCapabilities.xml",
    response_class=Response,
    responses={200: {"description": "WMTS 1.0.0 capabilities", "content": {"application/xml": {}}}},
)
def mission_wmts(
    request: Request,
    mission: str,
    service: ServiceDep,
    _: Annotated[Caller, Depends(require_mission_reader)],
    tms: Annotated[str, Query()] = WEB_MERCATOR_ID,
) -> Response:
    """WMTS 1.0.0 capabilities: the mission's cost, sigma and confidence layers and the
    scene imagery, only the zoom levels that exist."""
    record = service.mission(mission)
    grid = service.scenes.open(record.scene).grid
    matrix_set = tms_for(tms, grid)
    base = _base(request)
    tile = "{TileMatrix}/{TileCol}/{TileRow}.png"
    layers = [
        (
            name,
            f"{record.scene} {name}",
            f"{base}/missions/{mission}/tiles/{tms}/{tile}?layer={name}",
        )
        for name in MISSION_LAYERS
    ]
    layers.append(
        ("imagery", f"{record.scene} imagery", f"{base}/scenes/{record.scene}/tiles/{tms}/{tile}")
    )
    xml = wmts_capabilities(f"mollsvc mission {mission}", layers, matrix_set, grid)
    return Response(xml, media_type="application/xml")


@router.get(
    "/legend/{name}.png",
    response_class=Response,
    responses={200: {"description": "colour bar", "content": {"image/png": {}}}},
)
def legend(name: str) -> Response:
    """A colour bar with labelled ticks for a colour map (cost, sigma, confidence, feature)."""
    return Response(
        legend_png(name), media_type="image/png", headers={"Cache-Control": "public, max-age=86400"}
    )
