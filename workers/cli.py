"""Commands of the jobs layer: `worker`, `job`, `align`, `route`, `export`, `select-features`.

Long commands submit a job to the queue and wait for it with a progress bar on stderr. On
the embedded defaults (no MOLLSVC_QUEUE_URL) the command consumes its own job in-process;
with a Redis queue, `mollsvc worker` processes do. `--no-wait` only queues the job and
prints its id (a later `mollsvc serve` or `mollsvc worker` runs it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from tqdm import tqdm

from mollsvc.cli import UsageError
from workers.queue import JobQueue
from workers.settings import WorkerSettings


def _queue(args: argparse.Namespace) -> JobQueue:
    overrides: dict = {"data_dir": args.data_dir, "cache_mb": args.cache_mb}
    if args.database_url:
        overrides["database_url"] = args.database_url
    if getattr(args, "queue_url", None):
        overrides["queue_url"] = args.queue_url
    return JobQueue(WorkerSettings(**overrides))


def _wait(queue: JobQueue, record: dict, label: str) -> dict:
    """Run (embedded) or await (Redis) the job with a progress bar; the final record."""
    embedded = not queue.settings.queue_url
    if embedded:
        queue.start_embedded()
    try:
        with tqdm(total=1.0, desc=label, unit="", file=sys.stderr, bar_format=_BAR) as bar:
            while True:
                record = queue.wait(record["id"], timeout=0.5)
                bar.n = record["progress"]
                bar.set_postfix_str(record["message"][:60])
                if record["state"] in ("done", "failed"):
                    break
    finally:
        if embedded:
            queue.stop()
    return record


_BAR = "{desc}: {percentage:3.0f}%|{bar}| {elapsed} {postfix}"


def run_job(
    args: argparse.Namespace, kind: str, params: dict, queue: JobQueue | None = None
) -> dict:
    """Submit (to `queue`, default the one of `args`), wait unless --no-wait, exit non-zero
    if the job failed; the result."""
    queue = queue or _queue(args)
    record = queue.submit(kind, params)
    if getattr(args, "no_wait", False):
        print(record["id"])
        return {}
    record = _wait(queue, record, f"{kind} {record['id']}")
    if record["state"] != "done":
        raise UsageError(f"job {record['id']} failed: {record['error']}")
    result = dict(record["result"])
    if result.get("files"):
        folder = queue.files_root / record["id"]
        result["files"] = {name: str(folder / name) for name in result["files"]}
    return {"job": record["id"], **result}


def _print(result: dict, as_json: bool) -> None:
    if not result:
        return
    if as_json:
        json.dump(result, sys.stdout, indent=1)
        print()
        return
    for key, value in result.items():
        if isinstance(value, dict | list) and len(json.dumps(value)) > 200:
            value = f"({len(value)} entries; --json shows them)"
        print(f"{key:<16} {value}")


# --- commands -------------------------------------------------------------------------------


def _cmd_worker(args: argparse.Namespace) -> int:
    queue = _queue(args)
    if args.healthcheck:
        queue.healthcheck()
        print("ok")
        return 0
    where = queue.settings.queue_url or f"{queue.settings.data_dir}/queue.db"
    print(f"mollsvc worker: consuming {where} with {args.threads} thread(s)", file=sys.stderr)
    queue.run_worker(args.threads)
    return 0


def _cmd_job_show(args: argparse.Namespace) -> int:
    queue = _queue(args)
    record = queue.get(args.id)
    if args.wait and record["state"] not in ("done", "failed"):
        record = queue.wait(args.id)
    _print(record, True)
    return 0 if record["state"] != "failed" else 1


def _cmd_job_list(args: argparse.Namespace) -> int:
    records = _queue(args).store.list(args.limit, args.kind)
    if args.json:
        _print({"jobs": records}, True)
        return 0
    for r in records:
        print(f"{r['id']}  {r['kind']:<18} {r['state']:<8} {r['progress']:5.0%}  {r['message']}")
    return 0


def _cmd_export_costmap(args: argparse.Namespace) -> int:
    result = run_job(args, "costmap-export", {"mission": args.mission})
    if result and args.out:
        Path(result["files"]["costmap.tif"]).replace(args.out)
        result["files"]["costmap.tif"] = str(args.out)
    _print(result, args.json)
    return 0


def _cmd_align(args: argparse.Namespace) -> int:
    params = {
        "mission": args.mission,
        "extent_m": args.extent,
        "step_m": args.step,
        "method": args.method,
        "model": args.model,
    }
    queue = _queue(args)
    result = run_job(args, "alignment", params, queue)
    if not result:
        return 0
    if args.apply:
        summary = queue.service.apply_offset(args.mission, *result["best_offset_m"])
        result["applied"] = {"model_version": summary["model_version"]}
    if args.json:
        _print(result, True)
        return 0
    e, n = result["best_offset_m"]
    print(f"best offset      east {e:+.3f} m, north {n:+.3f} m (refined)")
    ge, gn = result["best_offset_on_grid_m"]
    print(f"on the grid      east {ge:+.3f} m, north {gn:+.3f} m")
    print(f"gain over zero   {result['gain_nats']:.2f} nats")
    print(f"examples         {result['n_examples']} used, {result['n_dropped']} dropped")
    for name, path in result["files"].items():
        print(f"{name:<16} {path}")
    if args.apply:
        print(f"applied          model version {result['applied']['model_version']}")
    return 0


def _cmd_route(args: argparse.Namespace) -> int:
    from mollsvc.service.routes import store_cost_raster

    try:
        waypoints = json.loads(Path(args.waypoints).read_text())
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot read waypoints {args.waypoints}: {exc}") from None
    params = {
        "waypoints": waypoints,
        "crs": args.crs,
        "risk": args.risk,
        "default_cost": args.default_cost,
        "connectivity": args.connectivity,
        "margin_m": args.margin,
    }
    if (args.mission is None) == (args.cost_tif is None):
        raise UsageError("give exactly one of --mission or --cost-tif")
    queue = _queue(args)
    if args.mission:
        params["mission"] = args.mission
    else:
        params["cost_raster"] = store_cost_raster(queue.service, Path(args.cost_tif))["id"]
    result = run_job(args, "routes", params, queue)
    if not result:
        return 0
    if args.out:
        collection = {k: v for k, v in result.items() if k != "job"}
        Path(args.out).write_text(json.dumps(collection))
    if args.json:
        _print(result, True)
        return 0
    for f in result["features"]:
        p = f["properties"]
        where = f"route {p['route']} leg {p['leg']}"
        if f["geometry"] is None:
            print(f"{where}: {p['error']}")
        else:
            print(
                f"{where}: cost {p['cost']:.1f}, {p['length_m']:.1f} m, "
                f"{p['time_s']:.0f} s, {p['cells']} cells"
            )
    t = result["properties"]
    print(f"total: cost {t['cost']:.1f}, {t['length_m']:.1f} m, {t['time_s']:.0f} s")
    return 0


def _cmd_select_features(args: argparse.Namespace) -> int:
    params = {"mission": args.mission, "create_mission": args.create_mission}
    _print(run_job(args, "feature-selection", params), args.json)
    return 0


def add_job_commands(commands: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    """Add this layer's commands to the `mollsvc` parser."""
    queued = argparse.ArgumentParser(add_help=False, parents=[common])
    queued.add_argument(
        "--queue-url",
        default=os.environ.get("MOLLSVC_QUEUE_URL"),
        help="redis://host:port/db (env MOLLSVC_QUEUE_URL; default: SQLite in the data dir, "
        "consumed by this command)",
    )
    waits = argparse.ArgumentParser(add_help=False, parents=[queued])
    waits.add_argument("--no-wait", action="store_true", help="queue the job, print its id")

    p = commands.add_parser("worker", parents=[queued], help="consume jobs until interrupted")
    p.add_argument("--threads", type=int, default=1, help="tasks run at once (default 1)")
    p.add_argument(
        "--healthcheck", action="store_true", help="exit 0 if the queue and database answer"
    )
    p.set_defaults(func=_cmd_worker)

    job = commands.add_parser("job", help="inspect jobs").add_subparsers(
        dest="job_command", required=True
    )
    p = job.add_parser("show", parents=[queued], help="a job's state, progress and result")
    p.add_argument("id")
    p.add_argument("--wait", action="store_true", help="wait until it is done or failed")
    p.set_defaults(func=_cmd_job_show)
    p = job.add_parser("list", parents=[queued], help="recent jobs")
    p.add_argument("--limit", type=int, default=20)
    p.add_argument("--kind")
    p.set_defaults(func=_cmd_job_list)

    export = commands.add_parser("export", help="export whole-scene products").add_subparsers(
        dest="export_command", required=True
    )
    p = export.add_parser(
        "costmap", parents=[waits], help="the mission's prior as a COG (cost, sigma, confidence)"
    )
    p.add_argument("mission")
    p.add_argument("--out", type=Path, help="move the COG here")
    p.set_defaults(func=_cmd_export_costmap)

    p = commands.add_parser(
        "align", parents=[waits], help="search the imagery/vehicle misregistration of a mission"
    )
    p.add_argument("mission")
    p.add_argument("--extent", type=float, default=6.3, help="search ±extent m (default 6.3)")
    p.add_argument("--step", type=float, help="step in m (default: one feature cell)")
    p.add_argument("--method", choices=["auto", "runs", "fft", "gather"], default="auto")
    p.add_argument(
        "--model",
        choices=["auto", "linear", "pooled"],
        default="auto",
        help="what scores a shift (auto: pooled where the features have mixture memberships)",
    )
    p.add_argument(
        "--apply", action="store_true", help="then set the offset and relearn the mission"
    )
    p.set_defaults(func=_cmd_align)

    p = commands.add_parser(
        "route", parents=[waits], help="least-cost legs between waypoints (GeoJSON out)"
    )
    p.add_argument(
        "--waypoints",
        required=True,
        help="GeoJSON file (lon/lat LineString/MultiPoint/Points, one route per feature), or "
        'JSON {"coordinates": [[x, y], …]} in --crs',
    )
    p.add_argument("--crs", help="CRS of non-GeoJSON waypoints (default: the cost grid's)")
    source = p.add_mutually_exclusive_group()
    source.add_argument("--mission", help="plan on this mission's prior cost")
    source.add_argument("--cost-tif", help="plan on this single-band cost GeoTIFF")
    p.add_argument("--risk", type=float, default=0.0, help="z: plan on exp(μ + zσ_p)")
    p.add_argument("--default-cost", type=float, default=1000.0, help="cost where not confident")
    p.add_argument("--connectivity", type=int, choices=[8, 16], default=8)
    p.add_argument("--margin", type=float, default=100.0, help="first crop margin (m)")
    p.add_argument("--out", type=Path, help="write the FeatureCollection here")
    p.set_defaults(func=_cmd_route)

    p = commands.add_parser(
        "select-features", parents=[waits], help="ARD feature selection on a mission"
    )
    p.add_argument("mission")
    p.add_argument(
        "--create-mission",
        action="store_true",
        help="also create a mission on the same scene that uses only the kept features",
    )
    p.set_defaults(func=_cmd_select_features)
