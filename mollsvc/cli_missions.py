"""`mollsvc mission …`: create, inspect, replay sample logs into, and predict with missions."""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from rasterio.windows import Window
from tqdm import tqdm

from mollsvc.errors import InvalidSamples
from mollsvc.learning import LEARNERS, POINT_ESTIMATES
from mollsvc.service.missions import Hyperparameters, MissionService, SampleBatch
from mollsvc.service.predictions import write_prediction_tif
from tiles.grid import transform_xy

SAMPLE_COLUMNS = ("x", "y", "cost", "range_m")


def _service(args: argparse.Namespace) -> MissionService:
    return MissionService.open(args.data_dir, args.database_url, args.cache_mb * 1024 * 1024)


def _cmd_create(args: argparse.Namespace) -> int:
    defaults = Hyperparameters()
    hyper = Hyperparameters(
        alpha=args.alpha if args.alpha is not None else defaults.alpha,
        sigma_l=args.sigma_l if args.sigma_l is not None else defaults.sigma_l,
        sigma_g=args.sigma_g if args.sigma_g is not None else defaults.sigma_g,
        max_range_m=args.max_range if args.max_range is not None else defaults.max_range_m,
        range_bucket_m=args.range_bucket
        if args.range_bucket is not None
        else defaults.range_bucket_m,
        confidence_sigma=args.confidence_sigma
        if args.confidence_sigma is not None
        else defaults.confidence_sigma,
        learner=args.learner or defaults.learner,
        component_noise=not args.shared_noise,
        correlation_m=args.correlation_m
        if args.correlation_m is not None
        else defaults.correlation_m,
        prior_cost=args.prior_cost,
        point_estimate=args.point_estimate,
    )
    record = _service(args).create_mission(args.scene, hyper, args.feature_set)
    print(json.dumps({"id": record.id}) if args.json else record.id)
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    summary = _service(args).summary(args.mission)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"mission {summary['id']} on scene {summary['scene']} ({summary['feature_set']})")
    print(
        f"  model version {summary['model_version']}, {summary['examples']} examples from "
        f"{summary['samples_received']} samples in {summary['batches']} batches"
    )
    if summary["independent_examples"] != summary["examples"]:
        print(f"  counted as    {summary['independent_examples']:g} independent examples")
    print(
        f"  offset        {summary['offset_m'][0]:+.2f} m east, "
        f"{summary['offset_m'][1]:+.2f} m north"
    )
    print(f"  hyperparams   {json.dumps(summary['hyperparameters'])}")
    print(f"  log evidence  {summary['log_evidence']:.2f}")
    if summary["component_sigma_l"] is not None:
        sigmas = ", ".join(f"{v:.2f}" for v in summary["component_sigma_l"])
        print(f"  σ_l per mixture component  {sigmas}")
    return 0


def read_sample_batches(path: Path, batch_size: int) -> Iterator[tuple[str, np.ndarray]]:
    """Batches (batch_id, rows (n, 4)) of a CSV with columns x, y, cost, range_m[, batch_id].

    Without a batch_id column, rows are cut into `batch_size` batches with ids
    "<first 16 hex of the file's SHA-256>#<index>": replaying the same log is idempotent,
    and another log (even under the same name) is new data. With the column, each batch's
    rows must be contiguous.
    """
    with open(path, "rb") as fh:
        digest = hashlib.file_digest(fh, "sha256").hexdigest()[:16]
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in SAMPLE_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise InvalidSamples(
                f"{path} lacks column(s) {', '.join(missing)}; need x, y, cost, range_m"
                " [, batch_id]"
            )
        has_ids = "batch_id" in reader.fieldnames
        current, rows, index, seen = None, [], 0, set()
        for line, rec in enumerate(reader, start=2):
            try:
                row = [float(rec[c]) for c in SAMPLE_COLUMNS]
            except (TypeError, ValueError):
                raise InvalidSamples(
                    f"{path}:{line}: x, y, cost, range_m must be numbers"
                ) from None
            key = rec["batch_id"] if has_ids else f"{digest}#{index}"
            if rows and (key != current or (not has_ids and len(rows) >= batch_size)):
                yield current, np.array(rows)
                seen.add(current)
                rows = []
                index += 1
                key = rec["batch_id"] if has_ids else f"{digest}#{index}"
            if key in seen:
                raise InvalidSamples(
                    f"{path}:{line}: batch_id {key!r} appears again after other batches; "
                    "a batch's rows must be contiguous"
                )
            current = key
            rows.append(row)
        if rows:
            yield current, np.array(rows)


def _add_counts(totals: dict[str, int], result: dict) -> None:
    for key, value in result.items():
        if (
            isinstance(value, int)
            and not isinstance(value, bool)
            and key
            not in (
                "model_version",
                "n_examples",
            )
        ):
            totals[key] = totals.get(key, 0) + value
        elif isinstance(value, dict):
            for reason, n in value.items():
                totals[f"rejected_{reason}"] = totals.get(f"rejected_{reason}", 0) + n
    totals["duplicate_batches"] = totals.get("duplicate_batches", 0) + int(result["duplicate"])
    totals["batches"] = totals.get("batches", 0) + 1
    totals["model_version"] = result["model_version"]
    totals["n_examples"] = result["n_examples"]


def _cmd_ingest(args: argparse.Namespace) -> int:
    service = _service(args)
    path = Path(args.samples)
    if not path.is_file():
        raise InvalidSamples(f"no such file: {path}")
    service.mission(args.mission)  # fail before any progress is drawn
    with open(path) as fh:
        n_rows = max(sum(1 for _ in fh) - 1, 0)
    totals: dict[str, int] = {}
    with tqdm(
        total=n_rows, unit=" samples", file=sys.stderr, desc=f"ingest {path.name}", leave=False
    ) as bar:
        for batch_id, rows in read_sample_batches(path, args.batch_size):
            batch = SampleBatch.from_rows(batch_id, rows, args.crs)
            _add_counts(totals, service.ingest(args.mission, batch).to_dict())
            bar.update(len(rows))
    if args.json:
        print(json.dumps(totals, indent=2))
    else:
        for key, value in totals.items():
            print(f"  {key:<22} {value}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    service = _service(args)
    record = service.mission(args.mission)
    grid = service.scenes.open(record.scene).grid
    if args.bounds:
        try:
            left, bottom, right, top = (float(v) for v in args.bounds.split(","))
        except ValueError:
            raise InvalidSamples("--bounds takes left,bottom,right,top") from None
        if args.crs:
            xs, ys = transform_xy(
                np.array([left, right, left, right]),
                np.array([bottom, bottom, top, top]),
                args.crs,
                grid.crs,
            )
            left, right, bottom, top = xs.min(), xs.max(), ys.min(), ys.max()
        window = grid.window_for_bounds(left, bottom, right, top)
    else:
        window = Window(0, 0, grid.width, grid.height)
    path = write_prediction_tif(service, args.mission, window, Path(args.out))
    print(json.dumps({"out": str(path)}) if args.json else path)
    return 0


def add_mission_commands(
    commands: argparse._SubParsersAction, common: argparse.ArgumentParser
) -> None:
    mission = commands.add_parser("mission", help="create, inspect, feed and query missions")
    sub = mission.add_subparsers(dest="mission_command", required=True)
    p = sub.add_parser("create", parents=[common], help="create a mission; prints its id")
    p.add_argument("--scene", required=True)
    p.add_argument("--feature-set", help="feature set id (default: the scene's)")
    p.add_argument("--alpha", type=float, help="prior precision of the weights")
    p.add_argument("--sigma-l", type=float, help="model noise σ_l (ln cost)")
    p.add_argument("--sigma-g", type=float, help="perception label noise σ_g (ln cost)")
    p.add_argument("--max-range", type=float, help="ignore estimates farther than this (m)")
    p.add_argument("--range-bucket", type=float, help="ranges within this bucket are equal (m)")
    p.add_argument("--confidence-sigma", type=float, help="σ_p below this is confident")
    p.add_argument(
        "--learner",
        choices=LEARNERS,
        help="what the weights multiply (default seed; experts: one model per mixture component)",
    )
    p.add_argument(
        "--shared-noise",
        action="store_true",
        help="experts: one σ_l for every component (default: each component's own)",
    )
    p.add_argument(
        "--correlation-m",
        type=float,
        help="labels are correlated over this distance (m): the cells of such a square "
        "count as one independent example (default 0: every cell)",
    )
    p.add_argument(
        "--prior-cost",
        type=float,
        help="the cost the model predicts before any example (default: a prior mean of 0, "
        "as first proposed)",
    )
    p.add_argument(
        "--point-estimate",
        choices=POINT_ESTIMATES,
        default=Hyperparameters().point_estimate,
        help="the cost a prediction serves: the posterior mean of ln cost (default, as first "
        "proposed) or the median of the distribution the model learns",
    )
    p.set_defaults(func=_cmd_create)
    p = sub.add_parser("info", parents=[common], help="model version, examples, evidence")
    p.add_argument("mission")
    p.set_defaults(func=_cmd_info)
    p = sub.add_parser("ingest", parents=[common], help="replay a CSV log of samples")
    p.add_argument("mission")
    p.add_argument("samples", help="CSV with columns x, y, cost, range_m[, batch_id]")
    p.add_argument("--crs", help="CRS of x, y (default: the scene's)")
    p.add_argument("--batch-size", type=int, default=2000)
    p.set_defaults(func=_cmd_ingest)
    p = sub.add_parser("predict", parents=[common], help="write cost, σ_p, confidence GeoTIFF")
    p.add_argument("mission")
    p.add_argument("--out", required=True)
    p.add_argument("--bounds", help="left,bottom,right,top (default: the whole scene)")
    p.add_argument("--crs", help="CRS of --bounds (default: the scene's)")
    p.set_defaults(func=_cmd_predict)
