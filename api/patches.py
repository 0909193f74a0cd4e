"""Encoding the vehicle's prior patch — shared by the HTTP route and the zenoh queryable,
so both answer with the same bytes."""

from __future__ import annotations

import io
import json
import math

import numpy as np

from api.settings import Settings
from mollsvc.costmaps import to_scale
from mollsvc.errors import InvalidParameters
from mollsvc.service.missions import MissionService, Prediction
from mollsvc.service.patches import prior_patch
from tiles.encode import encode_geotiff, encode_npy
from tiles.grid import GridSpec

NPY_MEDIA = "application/x-npy"
FORMATS = ("npy", "tif", "json")
SCALES = ("cost", "occupancy", "nav2")


def encode_patch(
    service: MissionService,
    settings: Settings,
    mission: str,
    x: float,
    y: float,
    radius: float,
    crs: str | None,
    fmt: str,
    scale: str,
    step: int = 1,
) -> tuple[bytes, str, dict[str, str]]:
    """(body, media type, headers) of the patch, one pixel per `step`×`step` scene cells
    (the prediction at the block's cell (step // 2, step // 2); radius ≤
    max_patch_radius_px pixels).

    npy: float16 (3, rows, cols) = [cost, sigma, confident] with NaN where no data, or with
    scale=occupancy|nav2 one integer array (rows, cols); tif: georeferenced bands; json:
    nested lists (radius / step ≤ max_json_patch_radius_m). Headers: X-Transform (GDAL geotransform
    of the patch in the scene CRS), X-CRS, X-Model-Version.
    """
    if fmt not in FORMATS:
        raise InvalidParameters(f"unknown format {fmt!r}; accepted: {', '.join(FORMATS)}")
    if scale not in SCALES:
        raise InvalidParameters(f"unknown scale {scale!r}; accepted: {', '.join(SCALES)}")
    if fmt == "json" and radius / step > settings.max_json_patch_radius_m:
        raise InvalidParameters(
            f"format=json is for radius ≤ {settings.max_json_patch_radius_m:g} m × step; "
            "use npy or tif"
        )
    with service.precedence.urgent():  # sample batches pause meanwhile
        pred, grid = prior_patch(
            service, mission, x, y, radius, crs, settings.max_patch_radius_px, step
        )
        return _encode(pred, grid, fmt, scale)


def _encode(
    pred: Prediction, grid: GridSpec, fmt: str, scale: str
) -> tuple[bytes, str, dict[str, str]]:
    known = np.isfinite(pred.cost)
    headers = {
        "X-Transform": ",".join(repr(v) for v in grid.transform.to_gdal()),
        "X-CRS": grid.crs.to_string(),
        "X-Model-Version": str(pred.model_version),
        "Cache-Control": "no-store",
    }
    if scale != "cost":
        levels = to_scale(pred.cost, pred.confident, scale)
        if fmt == "json":
            return _json(grid, pred, {scale: levels.tolist()}), "application/json", headers
        if fmt == "tif":
            body = encode_geotiff(
                levels[None].astype(np.float32), ~known, grid.crs, grid.transform, [scale]
            )
            return body, "image/tiff", headers
        buf = io.BytesIO()
        np.save(buf, levels)
        return buf.getvalue(), NPY_MEDIA, headers
    stack = np.stack([pred.cost, pred.sigma, pred.confident.astype(np.float32)])
    if fmt == "json":
        payload = {
            "cost": np.round(pred.cost, 2).tolist(),
            "sigma": np.round(pred.sigma, 4).tolist(),
            "confident": pred.confident.tolist(),
        }
        return _json(grid, pred, payload), "application/json", headers
    if fmt == "tif":
        bands = ["cost", "sigma", "confidence"]
        return encode_geotiff(stack, ~known, grid.crs, grid.transform, bands), "image/tiff", headers
    return encode_npy(stack, ~known), NPY_MEDIA, headers


def _json(grid: GridSpec, pred: Prediction, payload: dict) -> bytes:
    doc = {
        "crs": grid.crs.to_string(),
        "transform": list(grid.transform.to_gdal()),
        "shape": [grid.height, grid.width],
        "model_version": pred.model_version,
        **{k: _nan_to_none(v) for k, v in payload.items()},
    }
    return json.dumps(doc).encode()


def _nan_to_none(values: list) -> list:
    return [[None if isinstance(v, float) and math.isnan(v) else v for v in row] for row in values]
