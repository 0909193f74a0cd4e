"""A priori route costing: least-cost legs between waypoints on a mission's prior cost or an
uploaded cost GeoTIFF, as RFC 7946 GeoJSON.

Frames: waypoints arrive as GeoJSON (lon/lat, EPSG:4326) or as [x, y] in a given CRS; they
are planned on the cost source's grid (rows, cols) and returned in lon/lat.

Planning cost (per metre) of a cell: from a mission, exp(μ + z·σ_p) (z the `risk` option;
0 plans on the median cost) where the prediction is confident, else `default_cost`; from
a GeoTIFF, its value (nodata, NaN and values ≤ 0 are impassable). Path cost = Σ step
length (m) × mean of the two cells' costs — the convention of skimage's MCP_Geometric.

Time model (`time_s`): `mollsvc.costs.speed_mps` — road (cost 16) at 5 m/s, cost 1600 at
0.5 m/s, floor 0.3 m/s; each step takes its length / speed(mean cost of its two cells).
"""

from __future__ import annotations

import math
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rasterio
from rasterio.errors import RasterioIOError
from rasterio.windows import Window

from mollsvc.costs import speed_mps
from mollsvc.errors import InvalidInput, InvalidParameters
from mollsvc.planning import InvalidEndpoint, NoPath, cost_to_go, plan_leg
from mollsvc.service.missions import MissionService
from tiles.encode import encode_geotiff
from tiles.grid import GridSpec, transform_xy

DEFAULT_MARGIN_M = 100.0
MAX_LEGS = 200


@dataclass(frozen=True)
class CostSpec:
    """Where costs come from: a mission (its prior) or an uploaded cost raster id."""

    mission: str | None = None
    cost_raster: str | None = None
    risk: float = 0.0
    default_cost: float = 1000.0
    connectivity: int = 8

    def check(self) -> None:
        if (self.mission is None) == (self.cost_raster is None):
            raise InvalidParameters("give exactly one of mission or cost_raster")
        if not (math.isfinite(self.risk) and -5 <= self.risk <= 5):
            raise InvalidParameters("risk (z, in σ_p) must be within [-5, 5]")
        if not (math.isfinite(self.default_cost) and self.default_cost > 0):
            raise InvalidParameters("default_cost must be > 0")
        if self.connectivity not in (8, 16):
            raise InvalidParameters("connectivity must be 8 or 16")


class CostSource:
    """Planning costs on a grid: `grid` and `read(window) -> (rows, cols) float64`."""

    def __init__(self, service: MissionService, spec: CostSpec) -> None:
        spec.check()
        self.service, self.spec = service, spec
        if spec.mission is not None:
            record = service.mission(spec.mission)
            self.grid = service.scenes.open(record.scene).grid
            self.version = record.version
        else:
            self.path = cost_raster_path(service, spec.cost_raster)
            with rasterio.open(self.path) as ds:
                self.grid = GridSpec(ds.crs, ds.transform, ds.width, ds.height)
                self.nodata = ds.nodata
            self.version = 0

    def read(self, window: Window) -> np.ndarray:
        if self.spec.mission is not None:
            p = self.service.predict(self.spec.mission, window)
            cost = np.exp(p.mu.astype(np.float64) + self.spec.risk * p.sigma)
            return np.where(p.confident, cost, self.spec.default_cost)
        with rasterio.open(self.path) as ds:
            data = ds.read(1, window=window, boundless=True, fill_value=np.nan).astype(np.float64)
        if self.nodata is not None and not np.isnan(self.nodata):
            data[data == self.nodata] = np.nan
        return data


# --- uploaded cost rasters ------------------------------------------------------------------


def cost_raster_path(service: MissionService, raster_id: str | None) -> Path:
    if not raster_id or not raster_id.isalnum():
        raise InvalidParameters(f"invalid cost raster id {raster_id!r}")
    path = service.scenes.data_dir / "cost-rasters" / f"{raster_id}.tif"
    if not path.is_file():
        raise InvalidParameters(f"no cost raster {raster_id!r}; upload one first")
    return path


def store_cost_raster(service: MissionService, source: Path) -> dict:
    """Check and keep an uploaded single-band cost GeoTIFF in a projected (metric) CRS;
    returns its id and grid."""
    try:
        with rasterio.open(source) as ds:
            if ds.count < 1 or ds.crs is None or not ds.crs.is_projected:
                raise InvalidInput(
                    "a cost raster must be a GeoTIFF with a projected CRS in metres "
                    f"(got {ds.crs or 'no CRS'}, {ds.count} bands)"
                )
            if abs(abs(ds.transform.a) - abs(ds.transform.e)) > 1e-9 * abs(ds.transform.a):
                raise InvalidInput("a cost raster needs square cells")
            ds.read(1, window=Window(0, 0, min(ds.width, 16), min(ds.height, 16)))
            grid = {"width": ds.width, "height": ds.height, "crs": ds.crs.to_string()}
    except RasterioIOError as exc:
        raise InvalidInput(f"not a readable GeoTIFF: {exc}") from None
    raster_id = uuid.uuid4().hex[:16]
    folder = service.scenes.data_dir / "cost-rasters"
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(source, folder / f".{raster_id}.tmp")
    (folder / f".{raster_id}.tmp").replace(folder / f"{raster_id}.tif")
    return {"id": raster_id, **grid}


# --- waypoints ------------------------------------------------------------------------------


def parse_routes(waypoints: dict, crs: str | None, grid: GridSpec) -> list[np.ndarray]:
    """Routes as (n, 2) float arrays of grid (x, y) metres. `waypoints` is GeoJSON (a
    LineString or MultiPoint, a Feature of one, or a FeatureCollection: one route per
    feature; a collection of Points is one route in feature order) in lon/lat, or
    {"coordinates": [[x, y], …]} / {"routes": [[[x, y], …], …]} in `crs`."""
    if not isinstance(waypoints, dict):
        raise InvalidParameters("waypoints must be a GeoJSON object or {'coordinates': …}")
    src = "EPSG:4326"
    kind = waypoints.get("type")
    if kind is None:
        src = crs or grid.crs
        if "routes" in waypoints:
            routes = waypoints["routes"]
        elif "coordinates" in waypoints:
            routes = [waypoints["coordinates"]]
        else:
            raise InvalidParameters("give coordinates [[x, y], …] or routes [[[x, y], …], …]")
    elif kind == "FeatureCollection":
        geoms = [f.get("geometry") or {} for f in waypoints.get("features", [])]
        if geoms and all(g.get("type") == "Point" for g in geoms):
            routes = [[g["coordinates"] for g in geoms]]
        else:
            routes = [_line(g) for g in geoms]
    elif kind == "Feature":
        routes = [_line(waypoints.get("geometry") or {})]
    else:
        routes = [_line(waypoints)]
    out = []
    for i, route in enumerate(routes):
        try:
            xy = np.asarray(route, np.float64)[:, :2]
        except (ValueError, TypeError, IndexError):
            raise InvalidParameters(f"route {i}: coordinates must be [x, y] pairs") from None
        if len(xy) < 2 or not np.isfinite(xy).all():
            raise InvalidParameters(f"route {i}: needs at least 2 finite waypoints")
        x, y = transform_xy(xy[:, 0], xy[:, 1], src, grid.crs)
        out.append(np.stack([x, y], axis=1))
    if not out:
        raise InvalidParameters("no routes in waypoints")
    if sum(len(r) - 1 for r in out) > MAX_LEGS:
        raise InvalidParameters(f"at most {MAX_LEGS} legs per request")
    return out


def _line(geometry: dict) -> list:
    if geometry.get("type") not in ("LineString", "MultiPoint"):
        raise InvalidParameters(
            f"waypoint geometries must be LineString or MultiPoint, not {geometry.get('type')}"
        )
    return geometry.get("coordinates", [])


def legs_of(routes: list[np.ndarray], grid: GridSpec) -> list[dict]:
    """One dict per leg: route, leg, start and goal (row, col); waypoints outside the grid
    are refused."""
    legs = []
    for r, xy in enumerate(routes):
        rows, cols = grid.xy_to_rowcol(xy[:, 0], xy[:, 1])
        inside = grid.contains(rows, cols)
        if not inside.all():
            bad = int(np.flatnonzero(~inside)[0])
            raise InvalidParameters(
                f"route {r}, waypoint {bad} ({xy[bad, 0]:.1f}, {xy[bad, 1]:.1f} in "
                f"{grid.crs}) is outside the cost grid (bounds {grid.bounds})"
            )
        for i in range(len(xy) - 1):
            legs.append(
                {
                    "route": r,
                    "leg": i,
                    "start": [int(rows[i]), int(cols[i])],
                    "goal": [int(rows[i + 1]), int(cols[i + 1])],
                }
            )
    return legs


# --- one leg --------------------------------------------------------------------------------


def cost_leg(
    source: CostSource, leg: dict, margin_m: float = DEFAULT_MARGIN_M
) -> tuple[dict, np.ndarray | None]:
    """Plan one leg on crops of the source around its endpoints (a margin of `margin_m`,
    or half the leg's length if more), grown until the crop's answer is provably the whole
    grid's (`plan_leg`). Returns the leg's GeoJSON Feature and the costs (rows, cols) of
    the crop it was proven on (None if there is no path)."""
    grid = source.grid
    res = grid.resolution
    crops: list[np.ndarray] = []  # the last one read is the crop the path was proven on

    def read(row0: int, col0: int, rows: int, cols: int) -> np.ndarray:
        crops[:] = [source.read(Window(col0, row0, cols, rows))]
        return crops[0]

    props = {"route": leg["route"], "leg": leg["leg"]}
    try:
        planned = plan_leg(
            read,
            tuple(leg["start"]),
            tuple(leg["goal"]),
            _first_margin(leg, margin_m / res),
            shape=(grid.height, grid.width),
            connectivity=source.spec.connectivity,
            resolution=res,
        )
    except (InvalidEndpoint, NoPath) as exc:
        return {
            "type": "Feature",
            "geometry": None,
            "properties": {**props, "error": str(exc)},
        }, None
    path = planned.path
    cells = path.cells
    crop_costs = crops[0]
    costs = crop_costs[cells[:, 0] - planned.crop.row0, cells[:, 1] - planned.crop.col0]
    step = np.hypot(*np.diff(cells, axis=0).T) * res
    mean_cost = 0.5 * (costs[1:] + costs[:-1])
    x, y = grid.rowcol_to_xy(cells[:, 0], cells[:, 1])
    lon, lat = transform_xy(x, y, grid.crs, "EPSG:4326")
    coords = np.round(np.stack([lon, lat], axis=1), 7).tolist()
    feature = {
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": coords},
        "properties": {
            **props,
            "cost": float(path.cost),
            "length_m": float(step.sum()),
            "time_s": float((step / speed_mps(mean_cost)).sum()),
            "cells": len(cells),
            "crop": list(planned.crop),
            "crops_tried": planned.attempts,
        },
    }
    return feature, crop_costs


def _first_margin(leg: dict, margin_cells: float) -> int:
    """The first crop's margin (cells): `margin_cells`, at least half the leg's length —
    about what a crop needs before its answer can be proven global (fewer re-plans)."""
    length = math.hypot(leg["goal"][0] - leg["start"][0], leg["goal"][1] - leg["start"][1])
    return max(8, int(margin_cells), int(0.5 * length))


def cost_to_go_tif(source: CostSource, leg: dict, crop: list[int], costs: np.ndarray) -> bytes:
    """The accumulated cost (cost × m) from the leg's start over the crop it was proven
    on (`crop` row0, col0, rows, cols; `costs` its planning costs, as `cost_leg` returns
    them), as a georeferenced float32 GeoTIFF (NaN where unreachable)."""
    row0, col0, rows, cols = crop
    start = (leg["start"][0] - row0, leg["start"][1] - col0)
    acc = cost_to_go(
        costs, start, connectivity=source.spec.connectivity, resolution=source.grid.resolution
    )
    window = Window(col0, row0, cols, rows)
    unreachable = ~np.isfinite(acc)
    return encode_geotiff(
        np.where(unreachable, np.nan, acc)[None].astype(np.float32),
        unreachable,
        source.grid.crs,
        source.grid.window_transform(window),
        ["cost_to_go"],
    )


def collect(features: list[dict], spec: CostSpec, version: int) -> dict:
    """The batch's FeatureCollection with totals over the legs that have a path."""
    ok = [f for f in features if f["geometry"] is not None]
    totals = {
        key: float(sum(f["properties"][key] for f in ok)) for key in ("cost", "length_m", "time_s")
    }
    return {
        "type": "FeatureCollection",
        "features": features,
        "properties": {
            "legs": len(features),
            "legs_without_path": len(features) - len(ok),
            **totals,
            "source": {"mission": spec.mission, "cost_raster": spec.cost_raster},
            "model_version": version,
            "risk": spec.risk,
            "default_cost": spec.default_cost,
            "connectivity": spec.connectivity,
            "cost_units": "cost × metres (mean of the two cells' costs × step length)",
            "time_model": "speed = max(0.3, 5·sqrt(16/cost)) m/s",
        },
    }
