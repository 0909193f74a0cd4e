"""The `mollsvc` command line. Progress goes to stderr; `--json` output to stdout.

Every command takes --data-dir (env MOLLSVC_DATA_DIR, default ./mollsvc-data).
Errors exit with status 2 and a one-line message saying what was wrong.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from rasterio.crs import CRS
from rasterio.enums import Resampling
from tqdm import tqdm

from mollsvc.cli_experiments import add_experiment_commands, metres_list
from mollsvc.cli_missions import add_mission_commands
from mollsvc.errors import MollsvcError
from mollsvc.features import FeatureParams, FeatureSet
from mollsvc.service.previews import write_previews
from mollsvc.service.scenes import (
    FeatureSetRegistry,
    ingest,
    load_feature_set_file,
    register_sample_scene,
    scene_summary,
)
from tiles.cache import DEFAULT_CACHE_BYTES, BlockCache
from tiles.errors import TilesError
from tiles.ingest import AssignedGeoref, InputRaster
from tiles.store import SceneStore


class UsageError(Exception):
    """Bad command-line input (reported in one line, exit status 2)."""


def _progress_bar(label: str) -> tuple[Callable[[float, str], None], Callable[[], None]]:
    bar = tqdm(total=1000, desc=label, file=sys.stderr, unit="‰", leave=False, dynamic_ncols=True)

    def update(fraction: float, message: str) -> None:
        bar.set_description(f"{label}: {message}", refresh=False)
        bar.update(max(0, round(fraction * 1000) - bar.n))

    return update, bar.close


def _store(args: argparse.Namespace) -> SceneStore:
    return SceneStore(args.data_dir, BlockCache(args.cache_mb * 1024 * 1024))


def _parse_crs(text: str | None) -> CRS | None:
    if text is None:
        return None
    try:
        return CRS.from_user_input(text)
    except ValueError:  # CRSError, and plain ValueError for e.g. 'EPSG:bogus'
        raise UsageError(
            f"unknown CRS {text!r}: give e.g. EPSG:32610 or a WKT/PROJ string"
        ) from None


def _parse_origin(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(
            f"--origin takes x,y in metres (upper-left corner), got {text!r}"
        ) from None
    return x, y


def _feature_set(data_dir: str, ref: str) -> FeatureSet:
    """A saved feature set by id, or one in a JSON file."""
    if Path(ref).suffix == ".json" and Path(ref).is_file():
        return load_feature_set_file(ref)
    return FeatureSetRegistry(data_dir).load(ref)


def _cmd_scene_ingest(args: argparse.Namespace) -> int:
    inputs = [
        InputRaster(kind, Path(path))
        for kind in ("image", "bw", "dem", "dsm", "dtm")
        if (path := getattr(args, kind)) is not None
    ]
    crs = _parse_crs(args.crs)
    assigned = None
    if args.pixel_size is not None or args.origin is not None:
        if args.pixel_size is None or args.origin is None or crs is None:
            raise UsageError("an assigned grid needs all of --pixel-size, --origin and --crs")
        if not args.pixel_size > 0:
            raise UsageError(f"--pixel-size must be > 0 m, got {args.pixel_size}")
        assigned = AssignedGeoref(crs, args.pixel_size, _parse_origin(args.origin))
    store = _store(args)
    featureset = _feature_set(args.data_dir, args.feature_set) if args.feature_set else None
    try:
        params = FeatureParams(
            gabor_wavelength_m=args.gabor_wavelength,
            window_m=args.window,
            context_m=args.context,
            height_steps_m=args.height_steps,
            mixture_components=args.mixture_components,
            seed=args.seed,
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    update, close = _progress_bar(f"ingest {args.name}")
    try:
        scene = ingest(
            store,
            args.name,
            inputs,
            resolution=args.resolution,
            crs=crs,
            assigned=assigned,
            resampling=Resampling[args.resampling],
            features=not args.no_features,
            params=params,
            featureset=featureset,
            progress=update,
        )
    finally:
        close()
    _print_summary(scene_summary(store, scene.name), args.json)
    return 0


def _cmd_scene_list(args: argparse.Namespace) -> int:
    store = _store(args)
    names = store.names()
    if args.json:
        print(json.dumps(names))
    else:
        for name in names:
            grid = store.open(name).grid
            print(f"{name}\t{grid.width}×{grid.height} px\t{grid.resolution:g} m\t{grid.crs}")
    return 0


def _cmd_scene_info(args: argparse.Namespace) -> int:
    _print_summary(scene_summary(_store(args), args.name), args.json)
    return 0


def _print_summary(summary: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    left, bottom, right, top = summary["bounds"]
    print(f"scene {summary['name']}")
    print(
        f"  grid        {summary['width']}×{summary['height']} px "
        f"at {summary['resolution_m']:g} m, "
        f"{summary['crs']} ({summary['area_km2']:.3f} km²)"
    )
    print(
        f"  bounds      {left:.2f}, {bottom:.2f}, {right:.2f}, {top:.2f} "
        "(left, bottom, right, top; m)"
    )
    print(f"  georef      {summary['georeference']['status']}")
    for name, layer in summary["layers"].items():
        print(f"  layer       {name}: {', '.join(layer['bands'])}")
    for fs_id, fs in summary["feature_sets"].items():
        print(f"  feature set {fs_id} ({len(fs['names'])} features)")
        for fname, (lo, hi) in fs["ranges"].items():
            print(f"    {fname:<12} raw range [{lo:.4g}, {hi:.4g}] → [-1, 1]")
    c = summary["cache"]
    print(
        f"  cache       {c['hits']} hits, {c['misses']} misses, {c['evictions']} evictions, "
        f"{c['bytes'] / 2**20:.1f}/{c['max_bytes'] / 2**20:.0f} MiB"
    )


def _cmd_sample(args: argparse.Namespace) -> int:
    """Ingest the bundled sample scene (once), write feature previews, print the summary."""
    store = _store(args)
    update, close = _progress_bar("ingest sample scene")
    try:
        name = register_sample_scene(store, update)
    finally:
        close()
    folder = Path(args.data_dir) / "previews" / name
    previews = write_previews(store.open(name), folder)
    summary = scene_summary(store, name)
    summary["previews"] = {"folder": str(folder), "files": [p.name for p in previews]}
    _print_summary(summary, args.json)
    if not args.json:
        print(f"previews    {len(previews)} PNGs in {folder}")
    return 0


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--data-dir",
        default=argparse.SUPPRESS,
        help="data directory (env MOLLSVC_DATA_DIR, default ./mollsvc-data)",
    )
    common.add_argument(
        "--cache-mb",
        type=int,
        default=argparse.SUPPRESS,
        help=f"block cache budget in MiB (default {DEFAULT_CACHE_BYTES >> 20})",
    )
    common.add_argument(
        "--database-url",
        default=argparse.SUPPRESS,
        help="SQLAlchemy URL of the mission store (env MOLLSVC_DATABASE_URL, default SQLite "
        "in the data dir)",
    )
    common.add_argument(
        "--json", action="store_true", default=argparse.SUPPRESS, help="JSON output"
    )
    return common


AddCommands = Callable[[argparse._SubParsersAction, argparse.ArgumentParser], None]


def build_parser(extra: Sequence[AddCommands] = ()) -> argparse.ArgumentParser:
    """The parser; `extra` adds commands from outer layers (serve, worker: see api.cli)."""
    common = _common()
    parser = argparse.ArgumentParser(prog="mollsvc", description=__doc__, parents=[common])
    commands = parser.add_subparsers(dest="command", required=True)

    scene = commands.add_parser("scene", help="ingest and inspect scenes").add_subparsers(
        dest="scene_command", required=True
    )
    p = scene.add_parser(
        "ingest", parents=[common], help="align inputs to one grid, store COGs, compute features"
    )
    p.add_argument("name", help="scene name (letters, digits, _ - .)")
    p.add_argument("--image", help="colour imagery (R, G, B[, NIR])")
    p.add_argument("--bw", help="black-and-white (single-band) imagery")
    elevation = p.add_argument_group("elevation (metres)")
    elevation.add_argument("--dem", help="digital elevation model")
    elevation.add_argument("--dsm", help="digital surface model (with --dtm: height above ground)")
    elevation.add_argument("--dtm", help="digital terrain model")
    grid = p.add_argument_group("scene grid")
    grid.add_argument(
        "--resolution", type=float, help="pixel size in metres (default: the imagery's)"
    )
    grid.add_argument(
        "--crs", help="projected metric CRS (default: the imagery's, or its UTM zone)"
    )
    grid.add_argument(
        "--pixel-size", type=float, help="assign a grid to non-georeferenced inputs: pixel size (m)"
    )
    grid.add_argument("--origin", help="assigned grid: x,y of the upper-left corner (m, --crs)")
    grid.add_argument(
        "--resampling", default="bilinear", choices=["nearest", "bilinear", "cubic", "average"]
    )
    feats = p.add_argument_group("features")
    feats.add_argument("--no-features", action="store_true", help="store the scene only")
    feats.add_argument(
        "--feature-set", help="apply a saved feature set (id, or a .json file) instead of fitting"
    )
    feats.add_argument(
        "--gabor-wavelength", type=float, default=FeatureParams.gabor_wavelength_m, help="m"
    )
    feats.add_argument(
        "--window", type=float, default=FeatureParams.window_m, help="mean/std window (m)"
    )
    feats.add_argument(
        "--context",
        type=metres_list,
        default=(),
        help="context windows (m, e.g. 1,3,10,20): intensity mean/std and CIELAB a*/b* means "
        "over each (default none)",
    )
    feats.add_argument(
        "--height-steps",
        type=metres_list,
        default=FeatureParams.height_steps_m,
        help="heights above ground (m) of the soft step features of a scene with a DSM and "
        "a DTM (default 0.25,0.5,1,2,4,8; '' none)",
    )
    feats.add_argument("--mixture-components", type=int, default=FeatureParams.mixture_components)
    feats.add_argument("--seed", type=int, default=FeatureParams.seed)
    p.set_defaults(func=_cmd_scene_ingest)

    p = scene.add_parser("list", parents=[common], help="list scenes")
    p.set_defaults(func=_cmd_scene_list)
    p = scene.add_parser("info", parents=[common], help="grid, bounds, bands, features, cache")
    p.add_argument("name")
    p.set_defaults(func=_cmd_scene_info)

    add_mission_commands(commands, common)
    add_experiment_commands(commands, common)

    p = commands.add_parser(
        "sample", parents=[common], help="ingest the bundled sample scene and write previews"
    )
    p.set_defaults(func=_cmd_sample)
    for add in extra:
        add(commands, common)
    return parser


def main(argv: Sequence[str] | None = None, extra: Sequence[AddCommands] = ()) -> int:
    """Run one command; exit status 2 with a one-line message on bad input."""
    parser = build_parser(extra)
    args = parser.parse_args(argv)
    defaults = {
        "data_dir": os.environ.get("MOLLSVC_DATA_DIR", "mollsvc-data"),
        "cache_mb": DEFAULT_CACHE_BYTES >> 20,
        "database_url": os.environ.get("MOLLSVC_DATABASE_URL"),
        "json": False,
    }
    for key, value in defaults.items():
        if not hasattr(args, key):
            setattr(args, key, value)
    try:
        return args.func(args)
    except (UsageError, TilesError, MollsvcError) as exc:
        print(f"mollsvc: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
