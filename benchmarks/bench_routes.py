"""Corner-to-corner least-cost path on a 12.25 M-cell real cost map: ours vs scikit-image.

Grid: 5714×2143 cells (2000 m × 750 m at 0.35 m), a mosaic of the nine Dubai tile 1
masks (../shared/data/dubai, real human labels of desert land, roads, a lagoon,
buildings) in reading order, repeated 7 rows × 2 cols, each nearest-resampled from its
assumed 0.5 m to 0.35 m, classes mapped to cost per metre (road 16, land 32, unlabeled
48, vegetation 10000, building and water 65535), float64. Path from cell (0, 0) to the
opposite corner, 8-connected, costs in cost × metres.

Ours: `mollsvc.planning.least_cost_path` (numba Dijkstra with a bucket queue).
Reference: `skimage.graph.MCP_Geometric(fully_connected=True, sampling=(0.35, 0.35))`,
`find_costs(starts, ends)` + `traceback`. Each side runs in its own subprocess, which
loads the grid and then plans; peak memory = that process's peak RSS (VmHWM) less the
peak of a process that only loads the grid. Times are the best of a few repeats; ours excludes the
JIT compile, which is measured in a separate subprocess with an empty numba cache.

Run: .venv/bin/python benchmarks/bench_routes.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED_DATA, print_table

RESOLUTION = 0.35  # m per cell
SOURCE_RESOLUTION = 0.5  # m per pixel assumed for the Dubai masks
FULL_SHAPE = (5714, 2143)
QUICK_SHAPE = (1200, 450)
CLASS_COST = {
    "Building": 65535.0,
    "Land (unpaved)": 32.0,
    "Road": 16.0,
    "Vegetation": 10000.0,
    "Water": 65535.0,
    "Unlabeled": 48.0,
}


def mask_costs(path: Path, legend: dict[str, str]) -> np.ndarray:
    """(rows, cols) float64 cost per metre of one RGB-coded Dubai mask."""
    rgb = cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    cost = np.full(rgb.shape[:2], CLASS_COST["Unlabeled"])
    for colour, name in legend.items():
        value = tuple(int(v) for v in colour.strip("()").split(","))
        cost[(rgb == value).all(axis=-1)] = CLASS_COST[name]
    return cost


def dubai_mosaic(shape: tuple[int, int]) -> np.ndarray:
    """The Dubai tile 1 masks as costs, resampled to RESOLUTION, tiled and cropped to
    `shape` (rows, cols)."""
    folder = SHARED_DATA / "dubai"
    legend = json.loads((folder / "legend.json").read_text())["mask_rgb_to_class"]
    scale = SOURCE_RESOLUTION / RESOLUTION
    parts = []
    for path in sorted((folder / "tile_1" / "masks").glob("image_part_*.png")):
        cost = mask_costs(path, legend)[:643]  # parts are 643 or 644 rows: make them equal
        parts.append(cv2.resize(cost, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST))
    part_rows, part_cols = parts[0].shape
    n_rows, n_cols = -(-shape[0] // part_rows), -(-shape[1] // part_cols)
    bands = [
        np.hstack([parts[(i * n_cols + j) % len(parts)] for j in range(n_cols)])
        for i in range(n_rows)
    ]
    return np.ascontiguousarray(np.vstack(bands)[: shape[0], : shape[1]])


def peak_mib() -> float:
    """This process's peak resident memory, MiB: VmHWM, not ru_maxrss, which in a child
    starts at the parent's RSS when it forked (Linux keeps it across exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmHWM in /proc/self/status: this benchmark needs Linux")


def best_time(fn, repeat: int) -> tuple[float, object]:
    """Smallest wall time (s) of `repeat` calls, and the last result."""
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), result


def warm_up(dtype: np.dtype) -> float:
    """Seconds to import the planner and plan on a tiny grid: JIT compile, or cache load."""
    t0 = time.perf_counter()
    from mollsvc.planning import least_cost_path

    least_cost_path(np.ones((8, 8), dtype), (0, 0), (7, 7), resolution=RESOLUTION)
    return time.perf_counter() - t0


def run_child(method: str, grid_file: str, repeat: int) -> dict:
    """Load the grid, then "load" (nothing more), "compile" (the warm-up only), "ours" or
    "mcp" (corner to corner); timings and peak RSS (MiB)."""
    grid = np.load(grid_file)
    goal = (grid.shape[0] - 1, grid.shape[1] - 1)
    out: dict = {}
    if method in ("compile", "ours"):
        out["warmup_s"] = warm_up(grid.dtype)
        out["warm_rss_mb"] = peak_mib()
    if method == "ours":
        from mollsvc.planning import least_cost_path

        out["seconds"], path = best_time(
            lambda: least_cost_path(grid, (0, 0), goal, resolution=RESOLUTION), repeat
        )
        out["cost"], out["cells"] = path.cost, path.cells.tolist()
        out["seconds_16"], path16 = best_time(
            lambda: least_cost_path(grid, (0, 0), goal, connectivity=16, resolution=RESOLUTION),
            repeat,
        )
        out["cost_16"] = path16.cost
    elif method == "mcp":
        from skimage.graph import MCP_Geometric

        def mcp() -> tuple[float, list]:
            m = MCP_Geometric(grid, fully_connected=True, sampling=(RESOLUTION, RESOLUTION))
            costs, _ = m.find_costs([(0, 0)], [goal])
            return float(costs[goal]), m.traceback(goal)

        out["seconds"], (out["cost"], cells) = best_time(mcp, repeat)
        out["cells"] = [list(c) for c in cells]
    out["peak_rss_mb"] = peak_mib()
    return out


def child(method: str, grid_file: Path, repeat: int, env: dict | None = None) -> dict:
    cmd = [sys.executable, __file__, "--child", method, str(grid_file), str(repeat)]
    out = subprocess.run(
        cmd, check=True, capture_output=True, text=True, env={**os.environ, **(env or {})}
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=f"a {QUICK_SHAPE} grid, 1 repeat")
    args = parser.parse_args()
    shape = QUICK_SHAPE if args.quick else FULL_SHAPE
    repeat = 1 if args.quick else 3
    load_before = os.getloadavg()[0]
    grid = dubai_mosaic(shape)
    with tempfile.TemporaryDirectory() as tmp:
        grid_file = Path(tmp) / "grid.npy"
        np.save(grid_file, grid)
        cold = child("compile", grid_file, 1, {"NUMBA_CACHE_DIR": str(Path(tmp) / "numba")})
        base = child("load", grid_file, 1)
        ours = child("ours", grid_file, repeat)
        ref = child("mcp", grid_file, 2 if repeat > 1 else 1)
    mem, mem_ref = (r["peak_rss_mb"] - base["peak_rss_mb"] for r in (ours, ref))
    rel = abs(ours["cost"] - ref["cost"]) / ref["cost"]
    same_path = ours["cells"] == ref["cells"]
    rows = [
        (
            "corner to corner, 8-connected, s",
            f"{ours['seconds']:.2f}",
            f"{ref['seconds']:.2f}",
            f"{ref['seconds'] / ours['seconds']:.1f}× faster",
        ),
        (
            "peak memory above the loaded grid, MiB",
            f"{mem:.0f}",
            f"{mem_ref:.0f}",
            f"{mem / mem_ref:.2f} of reference",
        ),
        (
            "  of which importing the planner (numba), MiB",
            f"{ours['warm_rss_mb'] - base['peak_rss_mb']:.0f}",
            "",
            "",
        ),
        (
            "peak RSS of the process, MiB",
            f"{ours['peak_rss_mb']:.0f}",
            f"{ref['peak_rss_mb']:.0f}",
            f"{ours['peak_rss_mb'] / ref['peak_rss_mb']:.2f}",
        ),
        (
            "path cost, cost × m",
            f"{ours['cost']:.6f}",
            f"{ref['cost']:.6f}",
            f"rel. diff {rel:.1e}",
        ),
        ("corner to corner, 16-connected, s", f"{ours['seconds_16']:.2f}", "—", "—"),
    ]
    rows_m, cols_m = (n * RESOLUTION for n in shape)
    print_table(
        f"Least-cost path, {shape[0]}×{shape[1]} cells ({grid.size / 1e6:.2f} M, "
        f"{rows_m:.0f} m × {cols_m:.0f} m at {RESOLUTION} m): Dubai tile 1 label mosaic "
        "→ cost; reference: skimage MCP_Geometric",
        rows,
    )
    print(
        f"\n- same cost to 1e-9: {rel <= 1e-9}; same cells as MCP's traceback: {same_path} "
        "(paths of equal cost differ by tie-breaking)"
    )
    print(
        f"- 16-connected path cost {ours['cost_16']:.6f} "
        f"({ours['cost_16'] / ours['cost']:.4f} of 8-connected)"
    )
    print(
        f"- JIT compile (empty numba cache, not in the times above): {cold['warmup_s']:.1f} s; "
        f"import + load from cache: {ours['warmup_s']:.2f} s"
    )
    print(
        f"- grid-only process peak RSS: {base['peak_rss_mb']:.0f} MiB "
        f"(the grid itself: {grid.nbytes / 2**20:.0f} MiB)"
    )
    print(
        f"- times: best of {repeat} (ours), {2 if repeat > 1 else 1} (reference); 1-min load "
        f"average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after on "
        f"{os.cpu_count()} CPUs"
    )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        print(json.dumps(run_child(sys.argv[2], sys.argv[3], int(sys.argv[4]))))
    else:
        main()
