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
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from mollsvc.alignment import MODELS
from mollsvc.features import FeatureParams
from mollsvc.learning import POINT_ESTIMATES, FeatureMap
from mollsvc.plots import png_figure
from mollsvc.service.missions import Hyperparameters, MissionService, shift_cells
from mollsvc.service.patches import MAX_PATCH_RADIUS_PX, widest_radius_m
from mollsvc.service.scenes import ingest, register_sample_scene
from mollsvc.sim.courses import draw_courses
from mollsvc.sim.drive import DriveParams
from mollsvc.sim.planner import OBJECTIVES, PlanningMap
from mollsvc.sim.table1 import format_table, plot_course, run_table1, summary, write_report
from mollsvc.sim.transport import InProcessClient
from mollsvc.sim.world import load_classes, read_legend, sample_world, world_from_classes
from tiles.ingest import AssignedGeoref, InputRaster

ELEVATION_OPTIONS = {
    "dem": "digital elevation model",
    "dsm": "digital surface model (with --dtm: height above ground)",
    "dtm": "digital terrain model",
}
"""A labelled scene's elevation inputs, by option (and input kind)."""

ELEVATION_CONFIDENCE_SIGMA = 5.0
"""The experiments' MOLL confidence threshold (σ_p, ln cost) on a scene of elevation only:
on the LiDAR tiles trusting σ_p < 5 rather than the service's 1 drove `seed` faster on
all six course sets measured, in the median and in total, with 11 interventions against
24; of 1, 1.5, 2, 3 and 5 the fastest in total (Table 1 in the README). The planner
weighs a prediction by its expected cost under σ_p, so a wide one makes its cell dearer."""


def _scene(
    args: argparse.Namespace,
    service: MissionService,
    image: str | None = None,
    labels: str | None = None,
    name: str | None = None,
    featureset=None,
    elevation: dict[str, str] | None = None,
):
    """(scene name, world, RGB image) of a labelled scene given as files (default: the
    experiment's own --image, --dem/--dsm/--dtm and --labels; without imagery or elevation
    the bundled sample; a training scene is given by `image` or `elevation`, {kind: path},
    and `labels`). `featureset`:
    apply that feature set instead of fitting one; else the scene's features are fitted
    with --mixture-components (a scene already there must have been). The RGB image is for
    plots: the imagery, else the height above ground (DSM and DTM) or the first
    elevation raster stretched to grey."""
    from mollsvc.cli import UsageError, _parse_crs, _parse_origin

    if image is None and elevation is None:  # the experiment's own scene
        image = args.image
        elevation = {k: getattr(args, k) for k in ELEVATION_OPTIONS if getattr(args, k)}
    elevation = elevation or {}
    labels = labels if labels is not None else args.labels
    if args.mixture_components < 1:
        raise UsageError(f"--mixture-components must be ≥ 1, got {args.mixture_components}")
    try:
        params = FeatureParams(
            mixture_components=args.mixture_components,
            context_m=tuple(args.context_m),
            height_steps_m=tuple(args.height_steps),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if image is None and not elevation:
        name = register_sample_scene(service.scenes, params=params)
        grid = service.scenes.open(name).grid
        from mollsvc.sample import sample_scene

        return name, sample_world(grid), _rgb(sample_scene().image)
    if labels is None or args.legend is None:
        raise UsageError("a labelled scene (--image or elevation) needs --labels and --legend")
    inputs = [InputRaster("image", Path(image))] if image else []
    inputs += [InputRaster(kind, Path(path)) for kind, path in elevation.items()]
    files = [i.path for i in inputs]
    name = name or args.name or Path(files[0]).stem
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
            inputs,
            assigned=assigned,
            crs=_parse_crs(args.crs) if assigned is None else None,
            params=params,
            featureset=featureset,
        )
    elif featureset is None:
        fs_id = service.scenes.open(name).manifest.get("default_feature_set")
        differ = ["no feature set"]
        if fs_id:
            held = service.featuresets.load(fs_id)
            want = params.for_inputs(held.inputs)
            pairs = (
                ("mixture components", held.params.mixture_components, want.mixture_components),
                ("context windows (m)", list(held.params.context_m), list(want.context_m)),
                ("height steps (m)", list(held.params.height_steps_m), list(want.height_steps_m)),
            )
            differ = [f"{have} {what}, not {want}" for what, have, want in pairs if have != want]
        if differ:
            raise UsageError(
                f"scene {name} is there with {'; '.join(differ)}: give another --name or --data-dir"
            )
    grid = service.scenes.open(name).grid
    classes, names = load_classes(Path(labels), read_legend(args.legend, args.legend_key))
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
    if image is None and {"dsm", "dtm"} <= elevation.keys():
        return name, world, _height_grey(elevation["dsm"], elevation["dtm"])
    return name, world, _rgb(files[0])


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


def _height_grey(dsm_path, dtm_path) -> np.ndarray:
    """Height above ground DSM − DTM as (rows, cols, 3) uint8 grey for plots (0 … 20 m)."""
    import rasterio

    with rasterio.open(dsm_path) as dsm, rasterio.open(dtm_path) as dtm:
        height = dsm.read(1, masked=True).astype(np.float32) - dtm.read(1, masked=True)
    grey = np.clip(np.ma.filled(height, 0.0) * (255.0 / 20.0), 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def _service(args: argparse.Namespace) -> MissionService:
    """The experiment's service, once the options that need no scene are checked."""
    _check_far_patch(args)
    return MissionService.open(args.data_dir, args.database_url, args.cache_mb << 20)


def _out(args: argparse.Namespace) -> Path:
    """The results folder (created)."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return out


EXPERIMENT_CORRELATION_M = 2.0
"""The experiments' and the demo's correlation length for MOLL's learner (m): labels of
cells closer than this are taken as one example's worth (README: measured on three scenes)."""

EXPERIMENT_PRIOR_COST = DriveParams().default_cost
"""The experiments' and the demo's prior cost for MOLL's learner: before any example its map
predicts what the planner assumes where nothing is known (not the cheapest cost)."""

EXPERIMENT_POINT_ESTIMATE = "mean"
"""The experiments' and the demo's point estimate for MOLL's learner. The median
(`--point-estimate median`) makes the better map (lower log-scale MAE on every scene
measured) but not the better planner input: the planner reads (μ, σ_p) as a Gaussian for
its probability of an impassable cell and its expected weights (README: Table 1 with each)."""

EXPERIMENT_DRIVE = DriveParams(push_every_s=DriveParams().prior_every_s)
"""In-process experiments send the samples gathered between two prior pulls as one batch
just before the pull: the model at every pull is the same as with a batch per tick (the
ledger is order-independent), in a tenth of the transactions."""


def _drive_moll(
    args,
    service: MissionService,
    name: str,
    world,
    every_s: float = 1e9,
    learner=None,
    references=None,
):
    """One MOLL mission (the service's default learner, or `learner`) driving seeded
    courses one after another for --minutes: its learning curve (scored every `every_s` of
    driving, with `references` — name → ln cost map — on the same cells) and id."""
    from mollsvc.cli import UsageError
    from mollsvc.sim.learning_curve import moll_curve

    _check_reach(args, world)
    try:
        courses = draw_courses(world, 50, seed=args.seed, min_distance_m=args.min_distance)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return moll_curve(
        service,
        name,
        world,
        courses,
        every_s=every_s,
        max_time_s=args.minutes * 60,
        params=_with_far_patch(EXPERIMENT_DRIVE, args),
        hyper=experiment_hyperparameters(args, learner),
        references=references,
    )


def _near_radius(args: argparse.Namespace) -> float:
    """--patch-radius where the command has it (table1), else the vehicle's default (m)."""
    return getattr(args, "patch_radius", DriveParams().patch_radius_m)


def _check_far_patch(args: argparse.Namespace) -> None:
    """--patch-radius/--far-radius/--far-resolution/--far-every, before the scene is
    ingested (their reach on the scene's grid: `_check_reach`)."""
    from mollsvc.cli import UsageError

    near = _near_radius(args)
    if not near > 0:
        raise UsageError("--patch-radius must be > 0 m")
    if args.far_radius < 0:
        raise UsageError("--far-radius must be ≥ 0 m (0: no far patch)")
    if args.far_radius and not (args.far_resolution > 0 and args.far_every > 0):
        raise UsageError("--far-resolution and --far-every must be > 0")
    if args.far_radius and args.far_radius <= near:
        raise UsageError(
            f"--far-radius ({args.far_radius:g} m) must exceed --patch-radius "
            f"({near:g} m): the near patch overrides the far one"
        )


def _check_reach(args: argparse.Namespace, world) -> None:
    """The near and far patches within the service's reach on this scene:
    MAX_PATCH_RADIUS_PX of their pixels (`mollsvc.service.patches.prior_patch`)."""
    from mollsvc.cli import UsageError

    cell = world.grid.resolution
    near = _near_radius(args)
    if not 0 < near <= widest_radius_m(cell):
        raise UsageError(
            f"--patch-radius must be in (0, {widest_radius_m(cell):g}] m on {cell:g} m cells "
            f"({MAX_PATCH_RADIUS_PX} cells)"
        )
    far_step = _with_far_patch(DriveParams(), args).far_step(cell)
    if args.far_radius > widest_radius_m(cell, far_step):
        raise UsageError(
            f"--far-radius must be ≤ {widest_radius_m(cell, far_step):g} m at "
            f"{far_step * cell:g} m pixels ({MAX_PATCH_RADIUS_PX} pixels)"
        )


def _with_far_patch(params: DriveParams, args: argparse.Namespace) -> DriveParams:
    return replace(
        params,
        far_radius_m=args.far_radius,
        far_resolution_m=args.far_resolution,
        far_every_s=args.far_every,
    )


def _cmd_table1(args: argparse.Namespace) -> int:
    from mollsvc.cli import UsageError

    apply_scene_defaults(args)
    experiment_hyperparameters(args, args.learner)  # bad values fail here, before any driving
    if args.replan_hysteresis < 0 or not args.prior_cap > 0:
        raise UsageError("--replan-hysteresis must be ≥ 0 and --prior-cap > 0")
    if not 0 <= args.recheck_odds < PlanningMap.lethal_clamp:
        raise UsageError(f"--recheck-odds must be in [0, {PlanningMap.lethal_clamp:g}) nats")
    if not 0 <= args.reread <= 60:
        raise UsageError("--reread must be in [0, 60] s")
    service = _service(args)
    name, world, image = _scene(args, service)
    _check_reach(args, world)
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

    def new_client(course, learner: str | None) -> InProcessClient:
        hyper = experiment_hyperparameters(args, learner)
        return InProcessClient(service, service.create_mission(name, hyper).id)

    columns = {
        "perception": ("perception", None),
        **{
            ("moll" if learner == args.learner else f"moll-{learner}"): ("moll", learner)
            for learner in dict.fromkeys(["seed", args.learner])
        },
        "oracle": ("oracle", None),
    }

    def log(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    params = replace(
        _with_far_patch(EXPERIMENT_DRIVE, args),
        patch_radius_m=args.patch_radius,
        objective=args.objective,
        replan_hysteresis=args.replan_hysteresis,
        prior_cap=args.prior_cap,
        risk_z=args.risk_z,
        recheck_odds=args.recheck_odds,
        reread_s=args.reread,
    )
    results = run_table1(world, courses, new_client, columns=columns, params=params, log=log)
    report = {
        "scene": name,
        "seed": args.seed,
        "objective": args.objective,
        "replan_hysteresis": params.replan_hysteresis,
        "prior_cap": params.prior_cap,
        "recheck_odds": params.recheck_odds,
        "reread_s": params.reread_s,
        "risk_z": params.risk_z,
        "patch_radius_m": params.patch_radius_m,
        **_far_report(args),
        "learner": args.learner,
        **_noise_report(args),
        **summary(results, courses),
    }
    out = _out(args)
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


def _cmd_learning_curve(args: argparse.Namespace) -> int:
    from mollsvc.costs import to_log_cost
    from mollsvc.sim import learning_curve as lc
    from mollsvc.sim.world import DEFAULT_CLASS_COSTS

    apply_scene_defaults(args)
    experiment_hyperparameters(args, args.learner)  # bad values fail here, before any driving
    service = _service(args)
    name, world, _ = _scene(args, service)
    fs_id = service.scenes.open(name).manifest["default_feature_set"]
    features = lc.scene_features(service, name, fs_id)
    truth = to_log_cost(world.cost)
    hyper = Hyperparameters()  # what moll_curve's mission learns with
    noise_var = hyper.sigma_l**2 + hyper.sigma_g**2
    report: dict = {"scene": name, "feature_set": fs_id, "seed": args.seed}
    rng = np.random.default_rng(args.seed)
    costs = json.loads(Path(args.class_costs).read_text()) if args.class_costs else None
    table = costs or DEFAULT_CLASS_COSTS
    training = []
    featureset = service.featuresets.load(fs_id)
    scenes = [(image, None, labels) for image, labels in args.train or []]
    scenes += [
        (None, {"dsm": dsm, "dtm": dtm}, labels) for dsm, dtm, labels in args.train_elevation or []
    ]
    for i, (image, elevation, labels) in enumerate(scenes):
        train_name, train_world, _ = _scene(
            args, service, image, labels, f"{name}-train-{i}", featureset, elevation
        )
        train_features = lc.scene_features(service, train_name, fs_id)
        training.append(lc.labelled_sample(train_features, train_world, 20_000, rng))
    alpha = float(np.mean(hyper.alpha))
    maps = {"oracle": lc.oracle_log_cost(features, truth, alpha, noise_var)}
    if args.learner != "seed":  # the same batch fit in the learner's own feature map
        fmap = FeatureMap(tuple(featureset.names), learner=args.learner)
        maps["oracle_learner"] = lc.oracle_log_cost(features, truth, alpha, noise_var, fmap=fmap)
    maps["constant"] = np.full_like(truth, np.median(truth))
    if training:
        maps["hand_trained"] = lc.hand_trained_log_cost(training, features, table, args.seed)
        report["hand_trained_scenes"] = [img or elev["dsm"] for img, elev, _ in scenes]
    everywhere = np.ones(world.grid.shape, bool)
    for key in ("oracle", "oracle_learner", "constant", "hand_trained"):  # levels: every cell
        report[f"{key}_mae"] = lc.mae(maps[key], truth, everywhere) if key in maps else None
    curve, mission = _drive_moll(args, service, name, world, args.every, args.learner, maps)
    report.update(
        learner=args.learner,
        **_noise_report(args),
        **_far_report(args),
        mission=mission,
        times_s=curve.times_s,
        moll_mae=curve.moll_mae,
        unsensed_cells=curve.unsensed_cells,
        unsensed_mae=curve.reference_mae,
    )
    seed_curve = None
    if args.learner != "seed":
        seed_curve, report["seed_mission"] = _drive_moll(
            args, service, name, world, args.every, "seed", maps
        )
        report["moll_seed_mae"] = seed_curve.moll_mae
        report["seed_unsensed_mae"] = seed_curve.reference_mae
    if "hand_trained" in maps:
        report["moll_below_hand_trained_after_s"] = lc.first_time_below(curve, "hand_trained")
        if seed_curve is not None:
            report["moll_seed_below_hand_trained_after_s"] = lc.first_time_below(
                seed_curve, "hand_trained"
            )
    out = _out(args)
    (out / f"{name}-learning-curve.json").write_text(json.dumps(report, indent=1))
    lc.plot_curve(report, out / f"{name}-learning-curve.png")
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
        return 0
    print(f"learning curve on {name} ({args.minutes:g} min of driving, MAE of ln cost)")
    oracle = f"  on every cell: oracle batch fit {report['oracle_mae']:.3f} (linear)"
    if report["oracle_learner_mae"] is not None:
        oracle += f", {report['oracle_learner_mae']:.3f} ({args.learner})"
    print(f"{oracle}; constant map {report['constant_mae']:.3f}")
    hand = curve.reference_mae.get("hand_trained")
    if hand is not None:
        print(f"  hand-trained MLP ({len(training)} other scenes) {report['hand_trained_mae']:.3f}")
        below = report["moll_below_hand_trained_after_s"]
        print(
            "  MOLL below the hand-trained map (on the same unsensed cells) after "
            + (f"{below / 60:.1f} min" if below is not None else "— (not within the run)")
        )
    print("  on the cells not sensed yet:")
    seed_mae = report.get("moll_seed_mae", [None] * len(curve.times_s))
    for i, (t, m, m0) in enumerate(zip(curve.times_s, curve.moll_mae, seed_mae, strict=True)):
        print(
            f"  {t / 60:5.1f} min  MOLL ({args.learner}) {m:.3f}"
            + (f"   hand-trained {hand[i]:.3f}" if hand is not None else "")
            + (f"   MOLL (seed) {m0:.3f}" if m0 is not None else "")
        )
    print(f"results: {out}/{name}-learning-curve.json, .png")
    return 0


def _aligned_drive(args, service: MissionService, name: str, world, shift) -> dict:
    """Drive MOLL on `world` misregistered by `shift` (east, north m), search the shift
    (again over twice the extent if the best is on the grid's border), apply it: the
    search result with the log-scale error on unsensed cells before and after, and the
    evidence surface as PNG bytes."""
    from rasterio.windows import Window

    from mollsvc.costs import to_log_cost
    from mollsvc.service.alignment import (
        AlignmentRequest,
        align_mission,
        result_json,
        surface_png,
    )
    from mollsvc.sim import learning_curve as lc
    from mollsvc.sim.world import misregistered

    world = misregistered(world, shift)  # what the vehicle meets on the ground
    curve, mission = _drive_moll(args, service, name, world, learner=args.learner)
    grid = world.grid
    truth = to_log_cost(world.cost)
    unsensed = ~curve.sensed

    def prior_errors() -> dict:
        p = service.predict(mission, Window(0, 0, grid.width, grid.height))
        error = lc.log_errors(p.mu.astype(np.float64), truth, unsensed)
        return {"mean": float(error.mean()), "median": float(np.median(error))}

    before = prior_errors()
    request = AlignmentRequest(model=args.model)
    result, base = align_mission(service, mission, request)
    found = result_json(result, base)
    extents = [found["grid"]["extent_m"]]
    if found["peak_on_border"]:  # the maximum may lie beyond the grid: search wider
        wider = replace(request, extent_m=2 * request.extent_m)
        result, base = align_mission(service, mission, wider)
        found = result_json(result, base)
        extents.append(found["grid"]["extent_m"])
    service.apply_offset(mission, *found["best_offset_m"])
    after = prior_errors()
    report = {
        "mission": mission,
        "imposed_offset_m": list(shift),
        **found,
        "searched_extents_m": extents,
        "mae_before": before["mean"],
        "mae_after": after["mean"],
        "median_error_before": before["median"],
        "median_error_after": after["median"],
    }
    return report, surface_png(result, base)


def _cmd_alignment(args: argparse.Namespace) -> int:
    """The imposed shift is judged against what the same search finds with none imposed
    (the control): real label rasters sit a fraction of a metre off their imagery, so the
    vehicle-frame truth is the imposed shift plus that inherent offset."""
    apply_scene_defaults(args)
    experiment_hyperparameters(args, args.learner)  # bad values fail here, before any driving
    service = _service(args)
    name, imagery_world, _ = _scene(args, service)
    shift = (-args.west, args.north)
    shifted, png = _aligned_drive(args, service, name, imagery_world, shift)
    control = None
    if args.control:
        control, _ = _aligned_drive(args, service, name, imagery_world, (0.0, 0.0))
    step = shifted["grid"]["step_m"]
    # the world moves by whole cells: the shift actually imposed
    d_row, d_col = shift_cells(*shift, imagery_world.grid.resolution)
    imposed = np.array([d_col, -d_row]) * imagery_world.grid.resolution
    inherent = np.asarray(control["best_offset_m"] if control else (0.0, 0.0))
    error = np.subtract(shifted["best_offset_m"], imposed + inherent)
    out = _out(args)
    report = {
        "scene": name,
        "driving_s_per_run": args.minutes * 60,
        **_far_report(args),
        "learner": args.learner,
        **_noise_report(args),
        **shifted,
        "imposed_on_cells_m": imposed.tolist(),
        "inherent_offset_m": inherent.round(4).tolist(),
        "error_m": error.round(4).tolist(),
        "error_vs_imposed_only_m": np.subtract(shifted["best_offset_m"], imposed).round(4).tolist(),
        "within_one_step": bool(np.all(np.abs(error) <= step)),
        "control": control,
    }
    (out / f"{name}-alignment.json").write_text(json.dumps(report, indent=1))
    (out / f"{name}-alignment.png").write_bytes(png)
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
        return 0
    e, n = shifted["best_offset_m"]
    print(
        f"alignment on {name}: imposed east {imposed[0]:+.2f} m, north {imposed[1]:+.2f} m "
        "(whole cells)"
    )
    if control:
        print(
            f"  control (nothing imposed) found east {inherent[0]:+.2f} m, "
            f"north {inherent[1]:+.2f} m: the labels' own offset from the imagery"
        )
    print(
        f"  found east {e:+.2f} m, north {n:+.2f} m: error {error.round(2).tolist()} m "
        f"against imposed + control (step {step} m, within one step: "
        f"{report['within_one_step']})"
    )
    print(
        f"  gain over zero shift {shifted['gain_nats']:.1f} nats, {shifted['n_examples']} examples"
    )
    print(
        f"  log-scale error on unsensed cells, mean / median: {shifted['mae_before']:.3f} / "
        f"{shifted['median_error_before']:.3f} before, {shifted['mae_after']:.3f} / "
        f"{shifted['median_error_after']:.3f} after applying"
    )
    print(f"results: {out}/{name}-alignment.json, .png")
    return 0


def _cmd_feature_selection(args: argparse.Namespace) -> int:
    import time

    from mollsvc.costs import to_log_cost
    from mollsvc.learning import BayesianLinearModel
    from mollsvc.sim import learning_curve as lc

    service = _service(args)
    name, world, _ = _scene(args, service)
    curve, mission = _drive_moll(args, service, name, world)
    record = service.mission(mission)
    hyper = service.hyper(record)
    _, kept = service.feature_selection(mission)
    names = service.feature_names(record)
    rows = service.missions.all_rows(mission)
    scene = service.scenes.open(name)
    X, valid = service.cell_features(
        scene, record.featureset_id, rows.cells, (record.offset_x, record.offset_y)
    )
    X, y = X[valid], rows.y[valid]
    features = lc.scene_features(service, name, record.featureset_id)
    truth = to_log_cost(world.cost)
    unsensed = ~curve.sensed
    report: dict = {"scene": name, "mission": mission, "examples": len(y), **_far_report(args)}
    report["models"] = {}
    for label, cols in (("full", names), ("ard", kept)):
        idx = [names.index(c) for c in cols]
        alpha = hyper.alpha if not isinstance(hyper.alpha, list) else float(np.mean(hyper.alpha))
        learn_s = float("inf")
        for _ in range(3):  # best of three: the figure is milliseconds
            model = BayesianLinearModel(
                len(idx), alpha=alpha, sigma_l=hyper.sigma_l, sigma_g=hyper.sigma_g
            )
            started = time.perf_counter()
            for lo in range(0, len(y), 2000):  # as the batches of a drive arrive
                model.stats.learn(X[lo : lo + 2000, idx], y[lo : lo + 2000])
                model.posterior()
            learn_s = min(learn_s, time.perf_counter() - started)
        flat = features.reshape(-1, features.shape[-1])[:, idx]
        ok = np.isfinite(flat).all(axis=1)
        mu = np.full(len(flat), np.nan)
        mu[ok] = model.predict(flat[ok])[0]
        report["models"][label] = {
            "features": cols,
            "k": len(cols),
            "learn_s": round(learn_s, 4),
            "mae_unsensed": lc.mae(mu.reshape(truth.shape), truth, unsensed),
        }
    out = _out(args)
    (out / f"{name}-feature-selection.json").write_text(json.dumps(report, indent=1))
    _plot_selection(report, out / f"{name}-feature-selection.png")
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
        return 0
    print(f"feature selection on {name}: {len(y)} examples after {args.minutes:g} min of driving")
    for label, m in report["models"].items():
        print(
            f"  {label:<5} k={m['k']:<3} learn {m['learn_s'] * 1000:7.1f} ms  "
            f"MAE on unsensed cells {m['mae_unsensed']:.3f}"
        )
    print(f"  kept: {', '.join(kept)}")
    print(f"results: {out}/{name}-feature-selection.json, .png")
    return 0


def _plot_selection(report: dict, path: Path) -> None:
    with png_figure(path, (5.5, 4)) as (_fig, ax):
        for label, m in report["models"].items():
            ax.scatter(m["learn_s"] * 1000, m["mae_unsensed"], s=60, label=f"{label} (k={m['k']})")
        ax.set_xlabel("learning time for all examples (ms)")
        ax.set_ylabel("log-scale MAE on unsensed cells (ln cost)")
        ax.set_title(f"full features vs ARD subset — {report['scene']}", fontsize=10)
        ax.legend(fontsize=8)


def experiment_hyperparameters(
    args: argparse.Namespace, learner: str | None
) -> Hyperparameters | None:
    """A MOLL mission's hyperparameters (an experiment's or the demo's): the service's
    defaults, with `learner` and the noise, confidence, correlation and prior-cost options
    where `args` has them (None: all defaults)."""
    shared = getattr(args, "shared_noise", False)
    confidence = getattr(args, "confidence_sigma", None)
    prior_sigma = getattr(args, "noise_prior_sigma_l", None)
    prior_n = getattr(args, "noise_prior_n", None)
    correlation = getattr(args, "correlation_m", None)
    prior_cost = getattr(args, "prior_cost", None)
    point = getattr(args, "point_estimate", None)
    given = (confidence, prior_sigma, prior_n, correlation, prior_cost, point)
    if not (learner or shared) and all(v is None for v in given):
        return None
    defaults = Hyperparameters()
    learner = learner or defaults.learner
    return Hyperparameters(
        learner=learner,
        component_noise=not shared,
        confidence_sigma=defaults.confidence_sigma if confidence is None else confidence,
        noise_prior_sigma_l=defaults.noise_prior_sigma_l if prior_sigma is None else prior_sigma,
        noise_prior_n=defaults.noise_prior_n if prior_n is None else prior_n,
        # the seed learner stays as first proposed: every cell an independent example
        correlation_m=defaults.correlation_m
        if correlation is None or learner == "seed"
        else correlation,
        # …and with a prior mean of 0; --prior-cost 0 asks for that too
        prior_cost=defaults.prior_cost if not prior_cost or learner == "seed" else prior_cost,
        # …serving the posterior mean
        point_estimate=defaults.point_estimate if point is None or learner == "seed" else point,
    )


def _far_report(args: argparse.Namespace) -> dict:
    """MOLL's far patch, for an experiment's report."""
    return {
        "far_radius_m": args.far_radius,
        "far_resolution_m": args.far_resolution,
        "far_every_s": args.far_every,
    }


def _noise_report(args: argparse.Namespace) -> dict:
    """The MOLL mission's noise and confidence settings, for an experiment's report."""
    hyper = experiment_hyperparameters(args, args.learner) or Hyperparameters()
    keys = (
        "component_noise",
        "noise_prior_n",
        "noise_prior_sigma_l",
        "confidence_sigma",
        "correlation_m",
        "prior_cost",
        "point_estimate",
    )
    return {k: getattr(hyper, k) for k in keys}


def apply_scene_defaults(args: argparse.Namespace) -> None:
    """MOLL's learner and confidence where `args` does not give them, by the experiment's
    kind of input — the best measured on it (Table 1 in the README): on a scene of
    elevation only (the LiDAR tiles) `seed` trusting σ_p < ELEVATION_CONFIDENCE_SIGMA, on
    imagery (the bundled scene included) `experts` with the service's confidence."""
    elevation_only = not args.image and any(getattr(args, k) for k in ELEVATION_OPTIONS)
    if not args.learner:
        args.learner = "seed" if elevation_only else "experts"
    if elevation_only and getattr(args, "confidence_sigma", None) is None:
        args.confidence_sigma = ELEVATION_CONFIDENCE_SIGMA


def _learner_option(p: argparse.ArgumentParser, seed_too: bool = True) -> None:
    """MOLL's learner and its settings; `seed_too`: the experiment also drives `seed`."""
    from mollsvc.learning import LEARNERS

    p.add_argument(
        "--learner",
        choices=LEARNERS,
        help="MOLL's learner (default by the scene, `apply_scene_defaults`: seed on elevation "
        "only, experts on imagery)"
        + ("; the seed's linear model is always driven too, for comparison" if seed_too else ""),
    )
    p.add_argument(
        "--shared-noise",
        action="store_true",
        help="one σ_l for every mixture component (default: the experts learner fits each "
        "component's own)",
    )
    p.add_argument(
        "--noise-prior-n",
        type=float,
        help="experts: how many examples the prior on each component's σ_l is worth",
    )
    p.add_argument(
        "--noise-prior-sigma-l",
        type=float,
        help="experts: the mode of each component's σ_l before its examples (default σ_l)",
    )
    p.add_argument(
        "--confidence-sigma",
        type=float,
        help="MOLL's prior is used where σ_p is below this (ln cost; default on a scene of "
        f"elevation only {ELEVATION_CONFIDENCE_SIGMA:g}, else the service's, "
        f"{Hyperparameters().confidence_sigma:g})",
    )
    moll_learning_options(p)


def moll_learning_options(p: argparse.ArgumentParser) -> None:
    """--correlation-m, --prior-cost and --point-estimate, MOLL's learner's (not the seed's)
    settings that differ from the service's defaults in the experiments and the demo."""
    p.add_argument(
        "--correlation-m",
        type=float,
        default=EXPERIMENT_CORRELATION_M,
        help="MOLL's learner (not the seed's): the cells of a square this wide (m) count as "
        f"one independent example (default {EXPERIMENT_CORRELATION_M:g}; 0: every cell)",
    )
    p.add_argument(
        "--prior-cost",
        type=float,
        default=EXPERIMENT_PRIOR_COST,
        help="MOLL's learner (not the seed's): the cost its map predicts before any example "
        f"(default {EXPERIMENT_PRIOR_COST:g}, the planner's cost for unknown cells; 0: a prior "
        "mean of 0, as first proposed)",
    )
    p.add_argument(
        "--point-estimate",
        choices=POINT_ESTIMATES,
        default=EXPERIMENT_POINT_ESTIMATE,
        help="MOLL's learner (not the seed's): the cost its map serves — the median of the "
        f"distribution it learns or the posterior mean (default {EXPERIMENT_POINT_ESTIMATE})",
    )


def _scene_options(p: argparse.ArgumentParser) -> None:
    scene = p.add_argument_group("labelled scene (default: the bundled sample)")
    scene.add_argument("--image", help="imagery")
    for kind, what in ELEVATION_OPTIONS.items():
        scene.add_argument(
            f"--{kind}", help=f"{what} (m): elevation features; alone, a scene of elevation only"
        )
    scene.add_argument("--labels", help="label raster or RGB-coded mask, same pixel grid")
    scene.add_argument("--legend", help="JSON: colour '(r, g, b)' or code → class name")
    scene.add_argument("--legend-key", help="the legend's table inside the JSON, if nested")
    scene.add_argument("--class-costs", help="JSON: class name → cost (default table)")
    scene.add_argument("--name", help="scene name (default: the image's file name)")
    scene.add_argument("--pixel-size", type=float, help="assigned grid: pixel size (m)")
    scene.add_argument("--origin", help="assigned grid: x,y of the upper-left corner (m)")
    scene.add_argument("--crs", help="assigned grid CRS, e.g. EPSG:32640")
    scene.add_argument(
        "--mixture-components",
        type=int,
        default=FeatureParams.mixture_components,
        help="mixture size of the scene's feature set (the bundled sample with another size "
        "is its own scene, e.g. dubai-sample-gmm12)",
    )
    scene.add_argument(
        "--context-m",
        type=metres_list,
        default=(),
        help="context windows of the scene's feature set, e.g. 1,3,10,20 (m; default none)",
    )
    scene.add_argument(
        "--height-steps",
        type=metres_list,
        default=FeatureParams.height_steps_m,
        help="heights above ground of the soft step features of a scene with a DSM and a DTM "
        "(m; default 0.25,0.5,1,2,4,8; '' none)",
    )


def metres_list(text: str) -> tuple[float, ...]:
    """'1,3,10,20' → (1.0, 3.0, 10.0, 20.0): an argparse type."""
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected metres separated by commas, got {text!r}"
        ) from None


def _course_options(p: argparse.ArgumentParser) -> None:
    """The seeded courses, MOLL's far patch and where results go: shared by every
    experiment."""
    p.add_argument("--seed", type=int, default=0, help="seed of the courses")
    p.add_argument("--min-distance", type=float, default=150.0, help="course length ≥ (m)")
    p.add_argument(
        "--far-radius",
        type=float,
        default=DriveParams().far_radius_m,
        help="radius (m) of the coarse prior patch MOLL pulls before the near one, so the "
        "planner sees the prior beyond it (0: none)",
    )
    p.add_argument(
        "--far-resolution",
        type=float,
        default=DriveParams().far_resolution_m,
        help="pixel size (m) of the far patch (rounded to whole scene cells)",
    )
    p.add_argument(
        "--far-every",
        type=float,
        default=DriveParams().far_every_s,
        help="seconds of driving between far-patch pulls",
    )
    p.add_argument("--out", default="experiments", help="folder for JSON and plots")


def add_experiment_commands(
    commands: argparse._SubParsersAction, common: argparse.ArgumentParser
) -> None:
    experiment = commands.add_parser(
        "experiment", help="simulated experiments on labelled scenes"
    ).add_subparsers(dest="experiment_command", required=True)
    p = experiment.add_parser(
        "table1", parents=[common], help="perception-only vs MOLL vs oracle on seeded courses"
    )
    _scene_options(p)
    p.add_argument("--courses", type=int, default=10)
    _learner_option(p)
    p.add_argument(
        "--objective",
        choices=OBJECTIVES,
        default=DriveParams().objective,
        help="what the planner minimises: cost × distance, or the time at the speed model",
    )
    p.add_argument(
        "--replan-hysteresis",
        type=float,
        default=DriveParams().replan_hysteresis,
        help="a new plan replaces the path followed only if that costs over (1 + this) × it",
    )
    p.add_argument(
        "--prior-cap",
        type=float,
        default=DriveParams().prior_cap,
        help="the most cost per metre a prior prediction weighs as (impassable included)",
    )
    p.add_argument(
        "--recheck-odds",
        type=float,
        default=DriveParams().recheck_odds,
        help="a seen cell whose log-odds of impassable is in (0, this] nats is not blocked "
        "but weighs as a prediction of impassable (one lethal reading: 3)",
    )
    p.add_argument(
        "--reread",
        type=float,
        default=DriveParams().reread_s,
        help="how long (s) the vehicle keeps its path, up to the cell before, to read again "
        "a cell ahead that one lethal reading's worth of evidence blocks, before it plans "
        "round it (0: never)",
    )
    p.add_argument(
        "--patch-radius",
        type=float,
        default=DriveParams().patch_radius_m,
        help=f"radius (m) of the prior patch MOLL pulls every 2 s (≤ {MAX_PATCH_RADIUS_PX} "
        "scene cells)",
    )
    p.add_argument(
        "--risk-z",
        type=float,
        default=DriveParams().risk_z,
        help="a confident prior cell's passable cost is exp(μ + z·σ_p): z > 0 plans on a "
        "pessimistic cost",
    )
    _course_options(p)
    p.add_argument("--max-distance", type=float, default=float("inf"), help="course length ≤ (m)")
    p.set_defaults(func=_cmd_table1)

    p = experiment.add_parser(
        "learning-curve",
        parents=[common],
        help="MAE of the prior vs driving time: MOLL, a hand-trained MLP, the oracle fit",
    )
    _scene_options(p)
    p.add_argument(
        "--train",
        nargs=2,
        action="append",
        metavar=("IMAGE", "LABELS"),
        help="another labelled scene (same legend and grid options) for the hand-trained "
        "baseline; repeat for more",
    )
    p.add_argument(
        "--train-elevation",
        nargs=3,
        action="append",
        metavar=("DSM", "DTM", "LABELS"),
        help="another labelled scene of elevation only (e.g. a LiDAR tile) for the "
        "hand-trained baseline; repeat for more",
    )
    p.add_argument("--minutes", type=float, default=10.0, help="driving time (min)")
    _learner_option(p)
    p.add_argument("--every", type=float, default=20.0, help="score every … s of driving")
    _course_options(p)
    p.set_defaults(func=_cmd_learning_curve)

    p = experiment.add_parser(
        "alignment",
        parents=[common],
        help="imagery misregistered by a known shift: does the search find it, does it help",
    )
    _scene_options(p)
    p.add_argument("--west", type=float, default=3.85, help="imposed shift west (m)")
    p.add_argument("--north", type=float, default=4.9, help="imposed shift north (m)")
    p.add_argument("--minutes", type=float, default=8.0, help="driving time before the search")
    p.add_argument(
        "--control",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also drive with no shift imposed, to measure the labels' own offset",
    )
    p.add_argument(
        "--model",
        choices=["auto", *MODELS],
        default="auto",
        help="what scores a shift (auto: pooled where the features have mixture memberships)",
    )
    _learner_option(p, seed_too=False)
    _course_options(p)
    p.set_defaults(func=_cmd_alignment)

    p = experiment.add_parser(
        "feature-selection",
        parents=[common],
        help="the full feature set vs the ARD-selected subset: MAE, learning time, k",
    )
    _scene_options(p)
    p.add_argument("--minutes", type=float, default=5.0, help="driving time (min)")
    _course_options(p)
    p.set_defaults(func=_cmd_feature_selection)
