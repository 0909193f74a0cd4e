"""The simulated vehicle's far prior patch: the coarse patch `DriveParams` pulls (1000 m at
2.5 m pixels) against the full-resolution one it stands for and against the 75 m near
patch, in one process on the same mission.

Scene: the bundled sample (a Dubai image at 0.5 m, 563 m × 529 m: the far patch holds all
of it) in a temporary data dir.
Mission: the experiments' `experts` learner, trained by one simulated MOLL drive of
TRAIN_S seconds on a seeded course (75 m patch only), so every patch below predicts with
the same posterior. Patches (`mollsvc.service.patches.prior_patch`, in-process, the paging
cache warm after one untimed call of each) around REPEATS points spread over the scene:

- far: radius FAR_RADIUS_M at step FAR_STEP (2.5 m pixels): what `DriveParams` pulls;
- references: the full-resolution patch of the same radius (what the far one replaces;
  beyond the service's 500-pixel limit, asked for here without it), and the 75 m near
  patch pulled every 2 s.

Each case gives the median and p90 wall time per patch, the cells predicted, and the
ratio of its time to the far patch's. Checked: each far pixel equals the full-resolution
patch at its block's centre cell (the same model; float32).

Run: .venv/bin/python benchmarks/bench_far_patch.py [--repeats 30]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import peak_rss_mb, print_table

from mollsvc.service.missions import Hyperparameters, MissionService
from mollsvc.service.patches import prior_patch
from mollsvc.service.scenes import register_sample_scene
from mollsvc.sim.courses import draw_courses
from mollsvc.sim.drive import DriveParams, drive
from mollsvc.sim.transport import InProcessClient
from mollsvc.sim.world import sample_world

TRAIN_S = 90.0
FAR_RADIUS_M, NEAR_RADIUS_M = DriveParams().far_radius_m, 75.0
FAR_STEP = DriveParams().far_step(0.5)  # on the bundled scene's 0.5 m cells
FAR = f"far ({FAR_RADIUS_M:g} m, {FAR_STEP * 0.5:g} m pixels)"
FULL = f"full resolution ({FAR_RADIUS_M:g} m, 0.5 m)"
UNLIMITED_PX = 10**6
HYPER = Hyperparameters(learner="experts", correlation_m=2.0, prior_cost=48.0)


def timed(fn, points: list[tuple[float, float]]) -> list[float]:
    """Wall seconds of fn(x, y) at each point."""
    out = []
    for x, y in points:
        started = time.perf_counter()
        fn(x, y)
        out.append(time.perf_counter() - started)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        service = MissionService.open(tmp)
        scene = register_sample_scene(service.scenes)
        world = sample_world(service.scenes.open(scene).grid)
        course = draw_courses(world, 1, seed=0, min_distance_m=100.0)[0]
        mission = service.create_mission(scene, HYPER).id
        params = DriveParams(max_time_s=TRAIN_S, far_radius_m=0.0)
        started = time.perf_counter()
        drive(
            world,
            course.start,
            course.goal,
            "moll",
            client=InProcessClient(service, mission),
            params=params,
        )
        train_s = time.perf_counter() - started
        record = service.mission(mission)
        print(
            f"mission trained by {TRAIN_S:g} s of driving ({train_s:.1f} s wall): "
            f"{record.stats.n:.0f} examples, model version {record.version}"
        )

        left, bottom, right, top = world.grid.bounds
        rng = np.random.default_rng(0)
        points = [
            (float(rng.uniform(left, right)), float(rng.uniform(bottom, top)))
            for _ in range(args.repeats)
        ]
        cases = {
            FAR: lambda x, y: prior_patch(service, mission, x, y, FAR_RADIUS_M, step=FAR_STEP),
            FULL: lambda x, y: prior_patch(
                service, mission, x, y, FAR_RADIUS_M, max_radius_px=UNLIMITED_PX
            ),
            "near (75 m, 0.5 m)": lambda x, y: prior_patch(service, mission, x, y, NEAR_RADIUS_M),
        }
        cells = {}
        for name, fn in cases.items():  # warm the paging cache, count the cells
            pred, _ = fn(*points[0])
            cells[name] = pred.cost.size
        # the far patch is the full one at its blocks' centre cells
        far, _ = cases[FAR](*points[0])
        full, _ = cases[FULL](*points[0])
        d_row = int(far.window.row_off) + FAR_STEP // 2 - int(full.window.row_off)
        d_col = int(far.window.col_off) + FAR_STEP // 2 - int(full.window.col_off)
        rows = d_row + FAR_STEP * np.arange(far.cost.shape[0])
        cols = d_col + FAR_STEP * np.arange(far.cost.shape[1])
        r_ok = (rows >= 0) & (rows < full.cost.shape[0])
        c_ok = (cols >= 0) & (cols < full.cost.shape[1])
        for band in ("cost", "sigma", "confident"):  # (NaN outside the scene in both)
            np.testing.assert_array_equal(
                getattr(far, band)[np.ix_(r_ok, c_ok)],
                getattr(full, band)[np.ix_(rows[r_ok], cols[c_ok])],
            )
        times = {name: timed(fn, points) for name, fn in cases.items()}

    far_median = statistics.median(times[FAR])
    rows_out = []
    for name, t in times.items():
        median = statistics.median(t)
        p90 = float(np.quantile(t, 0.9))
        rows_out.append(
            (
                name,
                f"{median * 1e3:.1f} ms median, {p90 * 1e3:.1f} ms p90, {cells[name]:,} cells",
                "far patch" if not name.startswith("far") else "—",
                "—" if name.startswith("far") else f"{median / far_median:.1f}× the far patch",
            )
        )
    print_table(f"prior patches over {args.repeats} points of the bundled scene", rows_out)
    print(f"peak RSS {peak_rss_mb():.0f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
