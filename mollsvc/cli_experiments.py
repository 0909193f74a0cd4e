"""`mollsvc experiment …`: the simulated experiments on any labelled scene given as files.

A scene is imagery (any raster; non-georeferenced ones with an assigned grid), a label
raster or RGB-coded mask of the same size, a legend (colour or code → class) and a class →
cost table (default `mollsvc.sim.world.DEFAULT_CLASS_COSTS`). Without files the bundled
sample scene is used. Results go to `--out` as JSON and PNG plots; a table is printed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

from mollsvc.service.missions import MissionService
from mollsvc.service.scenes import ingest, register_sample_scene
from mollsvc.sim.courses import draw_courses
from mollsvc.sim.table1 import format_table, plot_course, run_table1, summary, write_report
from mollsvc.sim.transport import InProcessClient
from mollsvc.sim.world import load_classes, read_legend, sample_world, world_from_classes
from tiles.ingest import AssignedGeoref, InputRaster


def _scene(args: argparse.Namespace, service: MissionService):
    """(scene name, world, RGB image) of the experiment's labelled scene."""
    from mollsvc.cli import UsageError, _parse_crs, _parse_origin

    if args.image is None:
        name = register_sample_scene(service.scenes)
        grid = service.scenes.open(name).grid
        from mollsvc.sample import sample_scene

        return name, sample_world(grid), _rgb(sample_scene().image)
    if args.labels is None or args.legend is None:
        raise UsageError("--image needs --labels and --legend")
    name = args.name or Path(args.image).stem
    if not service.scenes.exists(name):
        assigned = None
        if args.pixel_size is not None:
            crs = _parse_crs(args.crs)
            if crs is None or args.origin is None:
                raise UsageError("an assigned grid needs --pixel-size, --origin and --crs")
            assigned = AssignedGeoref(crs, args.pixel_size, _parse_origin(args.origin))
        ingest(
            service.scenes,
            name,
            [InputRaster("image", Path(args.image))],
            assigned=assigned,
            crs=_parse_crs(args.crs) if assigned is None else None,
        )
    grid = service.scenes.open(name).grid
    classes, names = load_classes(Path(args.labels), read_legend(args.legend, args.legend_key))
    if classes.shape != grid.shape:
        raise UsageError(
            f"the labels are {classes.shape[0]}×{classes.shape[1]}, the scene grid "
            f"{grid.height}×{grid.width}: give labels on the imagery's own pixel grid"
        )
    costs = json.loads(Path(args.class_costs).read_text()) if args.class_costs else None
    try:
        world = world_from_classes(grid, classes, names, costs)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return name, world, _rgb(args.image)


def _rgb(path) -> np.ndarray:
    """The imagery as (rows, cols, 3) uint8 for plots (first three bands, stretched)."""
    import warnings

    import rasterio
    from rasterio.errors import NotGeoreferencedWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NotGeoreferencedWarning)
        ds = rasterio.open(path)
    with ds:
        data = ds.read(list(range(1, min(ds.count, 3) + 1)))
    if data.shape[0] < 3:
        data = np.repeat(data[:1], 3, axis=0)
    rgb = np.moveaxis(data, 0, -1)
    if rgb.dtype != np.uint8:
        rgb = cv2.normalize(rgb.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX)
    return rgb.astype(np.uint8)


def _cmd_table1(args: argparse.Namespace) -> int:
    from mollsvc.cli import UsageError

    service = MissionService.open(args.data_dir, args.database_url, args.cache_mb << 20)
    name, world, image = _scene(args, service)
    try:
        courses = draw_courses(
            world,
            args.courses,
            seed=args.seed,
            min_distance_m=args.min_distance,
            max_distance_m=args.max_distance,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None

    def new_client(course) -> InProcessClient:
        return InProcessClient(service, service.create_mission(name).id)

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    results = run_table1(world, courses, new_client, log=log)
    report = {"scene": name, "seed": args.seed, **summary(results, courses)}
    out = Path(args.out)
    path = write_report(report, out)
    for c in courses:
        plot_course(image, world, c, results[c.index], out / f"{name}-course-{c.index}.png")
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
    else:
        print(f"Table 1 on {name}: {len(courses)} courses (seed {args.seed})")
        print(format_table(report))
        print(f"results: {path}; plots: {out}/{name}-course-*.png")
    return 0


def add_experiment_commands(
    commands: argparse._SubParsersAction, common: argparse.ArgumentParser
) -> None:
    experiment = commands.add_parser(
        "experiment", help="simulated experiments on labelled scenes"
    ).add_subparsers(dest="experiment_command", required=True)
    p = experiment.add_parser(
        "table1", parents=[common], help="perception-only vs MOLL vs oracle on seeded courses"
    )
    scene = p.add_argument_group("labelled scene (default: the bundled sample)")
    scene.add_argument("--image", help="imagery")
    scene.add_argument("--labels", help="label raster or RGB-coded mask, same pixel grid")
    scene.add_argument("--legend", help="JSON: colour '(r, g, b)' or code → class name")
    scene.add_argument("--legend-key", help="the legend's table inside the JSON, if nested")
    scene.add_argument("--class-costs", help="JSON: class name → cost (default table)")
    scene.add_argument("--name", help="scene name (default: the image's file name)")
    scene.add_argument("--pixel-size", type=float, help="assigned grid: pixel size (m)")
    scene.add_argument("--origin", help="assigned grid: x,y of the upper-left corner (m)")
    scene.add_argument("--crs", help="assigned grid CRS, e.g. EPSG:32640")
    p.add_argument("--courses", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--min-distance", type=float, default=150.0, help="m")
    p.add_argument("--max-distance", type=float, default=float("inf"), help="m")
    p.add_argument("--out", default="experiments", help="folder for JSON and plots")
    p.set_defaults(func=_cmd_table1)
