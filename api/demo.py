"""`mollsvc demo`: serve the bundled sample scene, drive the simulated vehicle over seeded
courses — perception only, MOLL through the HTTP API, and the oracle prior — print the
Table-1 comparison and the viewer URL, write the plots, keep serving until Ctrl-C.

MOLL's vehicle talks to the server exactly as a real one: npy sample batches every tick
(POST /missions/{m}/samples, with its position, so the map viewer shows the track) and a
75 m prior patch every 2 s and a coarse 1000 m one every 10 s (GET /missions/{m}/prior,
step=5: the whole bundled scene at 2.5 m pixels) on loopback.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import threading
import time
import urllib.request
from pathlib import Path

import cv2

from api.app import create_app
from api.cli import check_bind
from api.settings import Settings
from mollsvc.cli import UsageError
from mollsvc.cli_experiments import experiment_hyperparameters, moll_learning_options
from mollsvc.learning import LEARNERS
from mollsvc.sample import sample_scene
from mollsvc.sim.courses import draw_courses
from mollsvc.sim.drive import DriveParams
from mollsvc.sim.table1 import format_table, plot_course, run_table1, summary, write_report
from mollsvc.sim.transport import HttpClient
from mollsvc.sim.world import sample_world


class BackgroundServer:
    """uvicorn serving `app` in a thread of this process."""

    def __init__(self, app, host: str, port: int) -> None:
        import uvicorn

        config = uvicorn.Config(app, host=host, port=port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)
        self.base = f"http://{host}:{port}"

    def start(self, timeout: float = 60.0) -> None:
        self.thread.start()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not self.thread.is_alive():
                raise RuntimeError("the server stopped while starting (is the port taken?)")
            try:
                with urllib.request.urlopen(f"{self.base}/healthz", timeout=2):
                    return
            except OSError:
                time.sleep(0.1)
        raise RuntimeError(f"the server did not answer at {self.base} within {timeout:.0f} s")

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(15)


def run_demo(args: argparse.Namespace) -> int:
    # (bad values fail here, before anything is served)
    hyper = experiment_hyperparameters(args, args.learner)
    settings = Settings(
        data_dir=args.data_dir,
        cache_mb=args.cache_mb,
        host=args.host or "127.0.0.1",
        port=args.port or 8000,
        **({"database_url": args.database_url} if args.database_url else {}),
    )
    check_bind(settings.host, bool(settings.tokens))
    token = next((t for t, g in settings.tokens.items() if g.role == "admin"), None)
    if settings.tokens and token is None:
        raise UsageError("the demo's vehicles need an admin token among MOLLSVC_TOKENS")
    app = create_app(settings)
    server = BackgroundServer(app, settings.host, settings.port)
    server.start()
    service = app.state.service
    scene = sample_scene().name
    world = sample_world(service.scenes.open(scene).grid)
    courses = draw_courses(
        world,
        args.courses,
        seed=args.seed,
        min_distance_m=args.min_distance,
        max_distance_m=args.max_distance,
    )
    viewer = f"{server.base}/map"
    print(f"mollsvc demo: serving on {server.base}/ — map viewer: {viewer}", flush=True)
    print(f"driving {len(courses)} seeded courses (seed {args.seed}) in 3 modes …", flush=True)
    missions: list[str] = []

    def new_client(course, learner: str | None) -> HttpClient:
        mission = service.create_mission(scene, hyper).id
        missions.append(mission)
        print(f"  course {course.index}: MOLL mission {mission} (watch it at {viewer})")
        return HttpClient(server.base, mission, world.grid, token)

    def log(line: str) -> None:
        print(f"  {line}", file=sys.stderr, flush=True)

    started = time.perf_counter()
    params = DriveParams()
    results = run_table1(world, courses, new_client, params=params, log=log)
    report = {
        "scene": scene,
        "seed": args.seed,
        "hyperparameters": hyper.to_dict(),  # MOLL's missions' (--learner is always given)
        "drive": dataclasses.asdict(params),  # the vehicle's and its planner's
        **summary(results, courses),
        "missions": missions,
    }
    report["wall_s"] = round(time.perf_counter() - started, 1)
    folder = Path(settings.data_dir) / "demo"
    write_report(report, folder)
    image = cv2.cvtColor(cv2.imread(str(sample_scene().image)), cv2.COLOR_BGR2RGB)
    plots = [
        plot_course(image, world, c, results[c.index], folder / f"course-{c.index}.png")
        for c in courses
    ]
    print()
    print(format_table(report))
    print()
    print(f"results: {folder / 'table1.json'}; plots: {', '.join(str(p) for p in plots)}")
    print(f"{report['wall_s']:.0f} s of driving; map viewer: {viewer}")
    print(f"MOLL missions: {', '.join(missions)}")
    if args.exit:
        server.stop()
        return 0
    print("serving until Ctrl-C", flush=True)
    try:
        while server.thread.is_alive():
            time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    server.stop()
    return 0


def add_demo_command(commands: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    p = commands.add_parser(
        "demo", parents=[common], help="serve the sample scene and drive the simulated vehicle"
    )
    p.add_argument("--host", help="bind address (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (default 8000)")
    p.add_argument("--courses", type=int, default=3, help="seeded courses (default 3)")
    p.add_argument("--seed", type=int, default=0, help="course seed (default 0)")
    p.add_argument("--min-distance", type=float, default=120.0, help="course length ≥ (m)")
    p.add_argument("--max-distance", type=float, default=220.0, help="course length ≤ (m)")
    p.add_argument(
        "--learner",
        choices=LEARNERS,
        default="experts",
        help="MOLL's learner (default experts: one model per mixture component, each with "
        "its own noise)",
    )
    moll_learning_options(p)
    p.add_argument("--exit", action="store_true", help="stop when the drives are done")
    p.set_defaults(func=run_demo)
