"""The job kinds: what each job does, as calls into the service layer.

A kind either runs whole (`run`) or fans out: `plan` returns one parameter dict per chunk,
`chunk` computes one (returning bytes stored with it) on any worker, and `finish` combines
every chunk's bytes into the result. `validate` checks and normalises parameters when the
job is submitted, so bad input is refused before anything is queued. Results are JSON;
files a job writes go to its folder (DATA_DIR/jobs/<id>/) and are listed in the result's
`files` (name → media type), downloadable at `GET /jobs/{id}/files/{name}`.

Every function is idempotent: a re-run after a worker died overwrites what the dead run
left behind and produces the same result.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rasterio.crs import CRS
from rasterio.windows import Window

from mollsvc.errors import InvalidParameters
from mollsvc.service.alignment import (
    AlignmentRequest,
    finish_alignment,
    freeze_examples,
    part_statistics,
    plan_parts,
    result_json,
    stats_bytes,
    stats_from_bytes,
    surface_geotiff,
    surface_png,
)
from mollsvc.service.exports import assemble_costmap, plan_bands, predict_band
from mollsvc.service.missions import MissionService
from mollsvc.service.routes import (
    CostSource,
    CostSpec,
    collect,
    cost_leg,
    cost_to_go_tif,
    legs_of,
    parse_routes,
)
from mollsvc.service.scenes import ingest, scene_summary
from tiles.ingest import AssignedGeoref, InputRaster

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class JobContext:
    """What a job runs with: the service layer, its id, its file folder, its run count."""

    service: MissionService
    job_id: str | None
    folder: Path | None
    attempt: int = 1

    def files(self) -> Path:
        """The job's folder, created on first use."""
        assert self.folder is not None
        self.folder.mkdir(parents=True, exist_ok=True)
        return self.folder


@dataclass(frozen=True)
class JobKind:
    name: str
    run: Callable[[JobContext, dict, Progress], object] | None = None
    plan: Callable[[JobContext, dict, Progress], list[dict]] | None = None
    chunk: Callable[[JobContext, dict, dict, Progress], bytes] | None = None
    finish: Callable[[JobContext, dict, list[bytes], Progress], object] | None = None
    validate: Callable[[JobContext, dict], dict] | None = None


# --- probe: a job that only sleeps (checks a deployment's queue end to end) -----------------


def _probe_validate(ctx: JobContext, params: dict) -> dict:
    seconds = params.get("seconds", 1.0)
    if not isinstance(seconds, int | float) or not 0 <= seconds <= 3600:
        raise InvalidParameters("seconds must be a number in [0, 3600]")
    return {"seconds": float(seconds)}


def _probe_run(ctx: JobContext, params: dict, progress: Progress) -> dict:
    start = time.monotonic()
    while (elapsed := time.monotonic() - start) < params["seconds"]:
        progress(elapsed / max(params["seconds"], 1e-9), f"slept {elapsed:.1f} s")
        time.sleep(min(0.1, params["seconds"] - elapsed))
    return {"slept_s": params["seconds"], "attempt": ctx.attempt}


# --- scene ingest ---------------------------------------------------------------------------


def _ingest_run(ctx: JobContext, params: dict, progress: Progress) -> dict:
    scenes = ctx.service.scenes
    name = params["name"]
    if ctx.attempt > 1 and scenes.exists(name):
        # an earlier run completed the scene and died before recording it
        return scene_summary(scenes, name)
    assigned = None
    if params.get("assigned"):
        a = params["assigned"]
        assigned = AssignedGeoref(
            CRS.from_user_input(a["crs"]), a["pixel_size"], tuple(a["origin"])
        )
    inputs = [InputRaster(kind, Path(path)) for kind, path in params["inputs"]]
    try:
        ingest(
            scenes,
            name,
            inputs,
            resolution=params.get("resolution"),
            crs=CRS.from_user_input(params["crs"]) if params.get("crs") else None,
            assigned=assigned,
            progress=progress,
        )
    finally:
        if params.get("cleanup"):
            shutil.rmtree(params["cleanup"], ignore_errors=True)
    return scene_summary(scenes, name)


# --- whole-scene cost map -------------------------------------------------------------------


def _costmap_validate(ctx: JobContext, params: dict) -> dict:
    record = ctx.service.mission(params["mission"])
    band_rows = int(params.get("band_rows", 2048))
    if band_rows < 512:
        raise InvalidParameters("band_rows must be at least 512")
    return {"mission": record.id, "band_rows": band_rows}


def _costmap_plan(ctx: JobContext, params: dict, progress: Progress) -> list[dict]:
    record = ctx.service.mission(params["mission"])
    grid = ctx.service.scenes.open(record.scene).grid
    bands = plan_bands(grid.height, grid.width, params["band_rows"])
    return [{"row_off": int(b.row_off), "rows": int(b.height)} for b in bands]


def _band(ctx: JobContext, params: dict, chunk: dict) -> Window:
    record = ctx.service.mission(params["mission"])
    width = ctx.service.scenes.open(record.scene).grid.width
    return Window(0, chunk["row_off"], width, chunk["rows"])


def _costmap_chunk(ctx: JobContext, params: dict, chunk: dict, progress: Progress) -> bytes:
    part = ctx.files() / "parts" / f"{chunk['row_off']}.npy"
    part.parent.mkdir(exist_ok=True)
    version = ctx.service.mission(params["mission"]).version
    data = predict_band(ctx.service, params["mission"], _band(ctx, params, chunk))
    tmp = part.with_suffix(".tmp.npy")
    np.save(tmp, data)
    tmp.replace(part)
    return json.dumps({"part": part.name, "model_version": version}).encode()


def _costmap_finish(ctx: JobContext, params: dict, payloads: list[bytes], progress: Progress):
    plan = _costmap_plan(ctx, params, progress)
    done = [json.loads(p) for p in payloads]
    parts = [
        (_band(ctx, params, chunk), ctx.files() / "parts" / d["part"])
        for chunk, d in zip(plan, done, strict=True)
    ]
    versions = sorted({d["model_version"] for d in done})
    progress(0.96, "writing the COG")
    out = assemble_costmap(ctx.service, params["mission"], parts, ctx.files() / "costmap.tif")
    shutil.rmtree(ctx.files() / "parts", ignore_errors=True)
    record = ctx.service.mission(params["mission"])
    return {
        "mission": record.id,
        # each row band is predicted with the model current when it ran: one version
        # unless the mission learned during the export
        "model_versions": versions,
        "bands": ["cost", "sigma", "confidence"],
        "bytes": out.stat().st_size,
        "files": {"costmap.tif": "image/tiff; application=geotiff; profile=cloud-optimized"},
    }


# --- feature selection (ARD) ----------------------------------------------------------------


def _selection_validate(ctx: JobContext, params: dict) -> dict:
    record = ctx.service.mission(params["mission"])
    create = bool(params.get("create_mission", False))
    learner = ctx.service.hyper(record).learner
    if create and learner != "seed":
        # an expanded learner's weights are band × component pairs: a band subset cannot
        # express which of them ARD kept
        raise InvalidParameters(
            f"create_mission needs a mission with the seed learner; mission {record.id} uses "
            f"{learner!r} (run without create_mission to get the ARD result for its weights)"
        )
    return {"mission": record.id, "create_mission": create}


def _selection_run(ctx: JobContext, params: dict, progress: Progress) -> dict:
    service = ctx.service
    progress(0.1, "running ARD")
    result, kept = service.feature_selection(params["mission"])
    record = service.mission(params["mission"])
    names = service.feature_names(record)
    out = {
        "mission": record.id,
        "model_version": record.version,
        "kept": kept,
        "dropped": [n for n in names if n not in kept],
        "alpha": dict(zip(names, np.round(result.alpha, 6).tolist(), strict=True)),
        "noise_var": result.noise_var,
        "iterations": result.n_iter,
        "created_mission": None,
    }
    if params["create_mission"]:
        out["created_mission"] = service.mission_on_features(record.id, kept).id
    return out


# --- misalignment search (chunks: slices of the examples, or blocks of shifts) -------------


def _alignment_request(params: dict) -> AlignmentRequest:
    return AlignmentRequest(params["extent_m"], params["step_m"], params["method"])


def _alignment_model(params: dict) -> str:
    """The resolved model (jobs queued before there was a choice scored with "linear")."""
    return params.get("model", "linear")


def _alignment_validate(ctx: JobContext, params: dict) -> dict:
    record = ctx.service.mission(params["mission"])
    request = AlignmentRequest(
        float(params.get("extent_m", 6.3)),
        None if params.get("step_m") is None else float(params["step_m"]),
        params.get("method", "auto"),
        params.get("model", "auto"),
    )
    grid = request.grid(ctx.service.scenes.open(record.scene).grid.resolution)
    model = request.resolved_model(ctx.service.feature_map(record))
    if record.stats.n < 1:
        raise InvalidParameters(f"mission {record.id} has no examples to align")
    return {
        "mission": record.id,
        "extent_m": request.extent_m,
        "step_m": request.step_m,
        "method": request.resolved_method,
        "model": model,
        "shifts": grid.size,
    }


def _alignment_grid(ctx: JobContext, params: dict):
    record = ctx.service.mission(params["mission"])
    resolution = ctx.service.scenes.open(record.scene).grid.resolution
    return _alignment_request(params).grid(resolution)


def _alignment_plan(ctx: JobContext, params: dict, progress: Progress) -> list[dict]:
    examples = freeze_examples(ctx.service, params["mission"])
    path = ctx.files() / "examples.npz"
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **examples)
    tmp.replace(path)
    return plan_parts(len(examples["y"]), _alignment_grid(ctx, params), params["method"])


def _examples(ctx: JobContext) -> dict[str, np.ndarray]:
    with np.load(ctx.files() / "examples.npz") as z:
        return {k: z[k] for k in z.files}


def _alignment_chunk(ctx: JobContext, params: dict, part: dict, progress: Progress) -> bytes:
    stats = part_statistics(
        ctx.service,
        params["mission"],
        _examples(ctx),
        _alignment_grid(ctx, params),
        params["method"],
        part,
        _alignment_model(params),
    )
    return stats_bytes(stats)


def _alignment_finish(ctx: JobContext, params: dict, payloads: list[bytes], progress: Progress):
    grid = _alignment_grid(ctx, params)
    result = finish_alignment(
        ctx.service,
        params["mission"],
        grid,
        params["method"],
        [stats_from_bytes(p) for p in payloads],
    )
    record = ctx.service.mission(params["mission"])
    base = (record.offset_x, record.offset_y)
    (ctx.files() / "evidence.tif").write_bytes(surface_geotiff(result))
    (ctx.files() / "evidence.png").write_bytes(surface_png(result, base))
    return {
        "mission": record.id,
        "examples_of_model_version": int(_examples(ctx)["version"]),
        **result_json(result, base),
        "files": {
            "evidence.tif": "image/tiff; application=geotiff",
            "evidence.png": "image/png",
        },
    }


# --- route costing (one chunk per leg) -----------------------------------------------------


def _spec(params: dict) -> CostSpec:
    return CostSpec(**params["cost"])


def _routes_validate(ctx: JobContext, params: dict) -> dict:
    spec = CostSpec(**{k: v for k, v in params.items() if k in CostSpec.__dataclass_fields__})
    source = CostSource(ctx.service, spec)
    routes = parse_routes(params.get("waypoints"), params.get("crs"), source.grid)
    legs = legs_of(routes, source.grid)
    margin = float(params.get("margin_m", 100.0))
    if not 0 < margin <= 10_000:
        raise InvalidParameters("margin_m must be in (0, 10000] m")
    return {
        "cost": {**spec.__dict__},
        "legs": legs,
        "margin_m": margin,
        "cost_to_go": bool(params.get("cost_to_go", False)),
        "model_version": source.version,
    }


def _routes_plan(ctx: JobContext, params: dict, progress: Progress) -> list[dict]:
    return params["legs"]


def _routes_chunk(ctx: JobContext, params: dict, leg: dict, progress: Progress) -> bytes:
    source = CostSource(ctx.service, _spec(params))
    feature, crop_costs = cost_leg(source, leg, params["margin_m"])
    if params["cost_to_go"] and feature["geometry"] is not None:
        name = _cost_to_go_name(leg)
        crop = feature["properties"]["crop"]
        (ctx.files() / name).write_bytes(cost_to_go_tif(source, leg, crop, crop_costs))
        feature["properties"]["cost_to_go"] = name
    return json.dumps(feature).encode()


def _cost_to_go_name(leg: dict) -> str:
    return f"cost_to_go-{leg['route']}-{leg['leg']}.tif"


def _routes_finish(ctx: JobContext, params: dict, payloads: list[bytes], progress: Progress):
    features = [json.loads(p) for p in payloads]
    result = collect(features, _spec(params), params["model_version"])
    names = [f["properties"]["cost_to_go"] for f in features if "cost_to_go" in f["properties"]]
    if names:
        result["files"] = {n: "image/tiff; application=geotiff" for n in names}
    return result


KINDS: dict[str, JobKind] = {
    k.name: k
    for k in (
        JobKind("probe", run=_probe_run, validate=_probe_validate),
        JobKind("scene-ingest", run=_ingest_run),
        JobKind(
            "costmap-export",
            plan=_costmap_plan,
            chunk=_costmap_chunk,
            finish=_costmap_finish,
            validate=_costmap_validate,
        ),
        JobKind("feature-selection", run=_selection_run, validate=_selection_validate),
        JobKind(
            "alignment",
            plan=_alignment_plan,
            chunk=_alignment_chunk,
            finish=_alignment_finish,
            validate=_alignment_validate,
        ),
        JobKind(
            "routes",
            plan=_routes_plan,
            chunk=_routes_chunk,
            finish=_routes_finish,
            validate=_routes_validate,
        ),
    )
}
