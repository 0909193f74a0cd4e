"""Map tiles over HTTP: imagery PNG against stock TiTiler on the same COG, and mission cost
tiles, from live servers on loopback.

Scene: the Autzen ortho (/work/shared/data/autzen/autzen.jpg, 3381×4484 px at 0.30 m once
warped to UTM) ingested with its feature stack into a temporary data dir (or --data-dir,
reused when the scene is there). Servers: ours is `api.app:create_app` (settings from
MOLLSVC_* variables, embedded defaults, no sample scene) and the reference is stock
`titiler.application.main:app` reading the scene's image COG by file:// URL, each one uvicorn
process with one worker in a subprocess on a free 127.0.0.1 port, started fresh.

Load: THREADS keep-alive clients (http.client) GET a list of WebMercatorQuad tiles once each,
in order, stopping at MAX_REQUESTS or MAX_SECONDS. Tiles are every tile of the TileJSON's
bounds at its maxzoom (the scene's native zoom), shuffled. Passes, in order:

- imagery uncached: each distinct tile once on the fresh server (block and tile caches cold);
- imagery repeat: the tiles again, reshuffled, REPEATS times (ours: the encoded-tile cache;
  TiTiler has none and renders again, with GDAL's block cache warm);
- imagery If-None-Match: the repeat list with each tile's ETag (ours answers 304; TiTiler
  sends no ETag, so its reference is its repeat pass);
- cost tiles (mission layer "cost", PNG) at native zoom and one coarser, each distinct tile
  once, on a mission trained with TRAIN_BATCHES batches whose model version is checked to
  be the same before and after (reference: the target rate).

Every answer is checked: 200 with a PNG body (304 with none for If-None-Match); failures and
connection errors are counted. VERIFY_TILES imagery tiles are decoded from both servers and
compared pixel by pixel. Latencies are client-side, send to last byte; server CPU (user +
system, all threads, from /proc) is given per pass as cores used and ms per response.

Run: .venv/bin/python benchmarks/bench_tiles.py [--profile-dir DIR]
(needs titiler.application in the venv; --profile-dir writes py-spy raw stacks of our server
for each pass).
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import morecantile
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED_DATA, print_table
from live import LoadResult, Server, cache_stats, mollsvc_server, py_spy, run_load, uvicorn_server

from mollsvc.service.scenes import ingest
from tiles.ingest import InputRaster
from tiles.store import Scene, SceneStore

SCENE = "autzen"
AUTZEN = SHARED_DATA / "autzen" / "autzen.jpg"
THREADS = 8
MAX_REQUESTS, MAX_SECONDS = 1500, 60.0
REPEATS = 3
VERIFY_TILES = 16
TRAIN_BATCHES, SAMPLES_PER_BATCH, RADIUS_M = 5, 2_000, 15.0
TARGETS = {"titiler_ratio": 10.0, "cached_per_s": 2_000.0, "cost_per_s": 150.0}
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
WEB_MERCATOR = morecantile.tms.get("WebMercatorQuad")

Requests = list[tuple[str, dict[str, str]]]
Check = Callable[[int, dict[str, str], bytes], bool]
Row = tuple[str, str, str, str]


def is_png(status: int, headers: dict[str, str], body: bytes) -> bool:
    return (
        status == 200 and headers.get("content-type") == "image/png" and body[:8] == PNG_SIGNATURE
    )


def is_not_modified(status: int, headers: dict[str, str], body: bytes) -> bool:
    return status == 304 and not body


def scene_with_features(data_dir: Path) -> Scene:
    """The Autzen scene with its feature stack in `data_dir`, ingested unless it is there."""
    store = SceneStore(data_dir)
    if not store.exists(SCENE):
        print(f"ingesting {AUTZEN} with features into {data_dir} …", file=sys.stderr)
        ingest(store, SCENE, [InputRaster("image", AUTZEN)], features=True)
    return store.open(SCENE)


def native_tiles(server: Server, tilejson_path: str, coarser: int = 0) -> tuple[int, list]:
    """(zoom, [(x, y), …]) of every tile over the TileJSON bounds at maxzoom − `coarser`."""
    status, _, body = server.get(tilejson_path)
    if status != 200:
        raise RuntimeError(f"{tilejson_path}: {status} {body[:200]!r}")
    doc = json.loads(body)
    z = doc["maxzoom"] - coarser
    return z, [(t.x, t.y) for t in WEB_MERCATOR.tiles(*doc["bounds"], zooms=[z])]


def shuffled(items: list, seed: int) -> list:
    out = list(items)
    random.Random(seed).shuffle(out)
    return out


def perceived_cost(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Simulated perception of (n, 3) RGB pixels: green (excess-green index > 0.1) is
    vegetation (10,000), bright is pavement (16), the rest field (48); log-normal noise."""
    r, g, b = rgb.astype(np.float64).T
    exg = (2 * g - r - b) / (r + g + b + 1.0)
    cost = np.where(exg > 0.1, 10_000.0, np.where(r + g + b > 450, 16.0, 48.0))
    return cost * rng.lognormal(0.0, 0.3, len(cost))


def train_mission(server: Server, scene: Scene) -> str:
    """A mission on the scene trained with TRAIN_BATCHES batches along the diagonal."""
    hyper = {"max_range_m": RADIUS_M}
    body = json.dumps({"scene": SCENE, "hyperparameters": hyper}).encode()
    mission = json.loads(server.request("POST", "/missions", body))["id"]
    grid = scene.grid
    reader = scene.reader("image")
    rng = np.random.default_rng(0)
    reach = int(np.ceil(RADIUS_M / grid.resolution))
    d_row, d_col = np.mgrid[-reach : reach + 1, -reach : reach + 1].reshape(2, -1)
    for i in range(TRAIN_BATCHES):
        f = (i + 1) / (TRAIN_BATCHES + 1)
        row0, col0 = int(f * grid.height), int(f * grid.width)
        rows, cols = row0 + d_row, col0 + d_col
        x, y = grid.rowcol_to_xy(rows, cols)
        (vx,), (vy,) = grid.rowcol_to_xy(np.array([row0]), np.array([col0]))
        range_m = np.hypot(x - vx, y - vy)
        pick = rng.choice(np.flatnonzero(range_m <= RADIUS_M), SAMPLES_PER_BATCH, replace=False)
        rgb = np.ma.getdata(reader.gather(rows[pick], cols[pick]))
        samples = np.column_stack(
            [x[pick], y[pick], perceived_cost(rgb, rng), range_m[pick]]
        ).round(3)
        batch = {"batch_id": f"train-{i}", "vehicle": {"x": vx, "y": vy}}
        batch["samples"] = samples.tolist()
        server.request("POST", f"/missions/{mission}/samples", json.dumps(batch).encode())
    return mission


def model_version(server: Server, mission: str) -> int:
    return json.loads(server.request("GET", f"/missions/{mission}"))["model_version"]


def pixel_agreement(ours: list[bytes], reference: list[bytes]) -> float:
    """Fraction of tile pixels where both tiles agree: both transparent, or both opaque with
    RGB within 1 level."""
    same = total = 0
    for a, b in zip(ours, reference, strict=True):
        img_a = cv2.imdecode(np.frombuffer(a, np.uint8), cv2.IMREAD_UNCHANGED)
        img_b = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_UNCHANGED)
        if img_a.shape != (256, 256, 4) or img_b.shape != (256, 256, 4):
            raise RuntimeError(f"tiles are not 256×256 RGBA: {img_a.shape}, {img_b.shape}")
        opaque_a, opaque_b = img_a[..., 3] > 0, img_b[..., 3] > 0
        close = np.abs(img_a[..., :3].astype(int) - img_b[..., :3]).max(axis=-1) <= 1
        same += int(((opaque_a == opaque_b) & (~opaque_a | close)).sum())
        total += opaque_a.size
    return same / total


def timed(
    server: Server,
    requests: Requests,
    args: argparse.Namespace,
    profile: str | None = None,
    check: Check = is_png,
) -> LoadResult:
    """One bounded load pass; with --profile-dir and a `profile` name, under py-spy."""
    out = args.profile_dir / f"{profile}.txt" if args.profile_dir and profile else None
    with py_spy(server.pid, out, args.max_seconds):
        return run_load(
            server,
            requests[: args.max_requests],
            threads=args.threads,
            max_seconds=args.max_seconds,
            check=check,
        )


def speed_rows(label: str, ours: LoadResult, ref: LoadResult | None, target: float) -> list[Row]:
    """Rate, p50, p99 and server CPU of ours against `ref`, or against the target rate."""
    unit = "req/s" if "304" in label else "tiles/s"
    if ref is None:
        rate = (f"≥{target:,.0f} (target)", f"{ours.rate / target:.2f}×")
        p50 = p99 = cpu = ("", "")
    else:
        rate = (f"{ref.rate:,.1f}", f"{ours.rate / ref.rate:,.1f}×")
        p50 = (f"{ref.ms(50):,.0f}", f"{ref.ms(50) / ours.ms(50):,.1f}×")
        p99 = (f"{ref.ms(99):,.0f}", f"{ref.ms(99) / ours.ms(99):,.1f}×")
        cpu = (cpu_use(ref), f"{cpu_ms(ref) / cpu_ms(ours):,.1f}×")
    return [
        (f"{label}: {unit}", f"{ours.rate:,.0f}", *rate),
        (f"{label}: p50 ms", f"{ours.ms(50):.1f}", *p50),
        (f"{label}: p99 ms", f"{ours.ms(99):.1f}", *p99),
        (f"{label}: server CPU cores, ms/response", cpu_use(ours), *cpu),
    ]


def cpu_ms(result: LoadResult) -> float:
    """Server CPU time per response, ms."""
    return result.server_cpu / len(result.calls) * 1e3


def cpu_use(result: LoadResult) -> str:
    return f"{result.server_cpu / result.elapsed:.2f}, {cpu_ms(result):.2f}"


def failures(result: LoadResult, status: int = 200) -> str:
    return f"{result.failed(status)} of {len(result.calls) + sum(result.errors.values())}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", type=Path, help="keep (or reuse) the ingested scene here")
    parser.add_argument("--threads", type=int, default=THREADS)
    parser.add_argument("--max-requests", type=int, default=MAX_REQUESTS)
    parser.add_argument("--max-seconds", type=float, default=MAX_SECONDS)
    parser.add_argument("--profile-dir", type=Path, help="py-spy raw stacks of our server")
    args = parser.parse_args()
    if args.profile_dir:
        args.profile_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = args.data_dir or Path(tmp) / "data"
        scene = scene_with_features(data_dir)
        cog = scene.path("image").resolve()
        rows: list[Row] = []
        with mollsvc_server(data_dir, register_sample=False) as ours:
            z, tiles = native_tiles(ours, f"/scenes/{SCENE}/tilejson.json")
            paths = [f"/scenes/{SCENE}/tiles/WebMercatorQuad/{z}/{x}/{y}.png" for x, y in tiles]
            first = [(p, {}) for p in shuffled(paths, 1)]
            again = [(p, {}) for p in shuffled(paths * REPEATS, 2)]
            cold = timed(ours, first, args, "imagery-uncached")
            before = cache_stats(ours)
            warm = timed(ours, again, args, "imagery-repeat")
            after = cache_stats(ours)
            etags = {c.path: c.etag for c in warm.calls + cold.calls if c.etag}
            conditional = [(p, {"If-None-Match": etags[p]}) for p, _ in again if p in etags]
            not_modified = timed(ours, conditional, args, "imagery-304", is_not_modified)
            verify = [ours.get(p)[2] for p, _ in first[:VERIFY_TILES]]

            mission = train_mission(ours, scene)
            version = model_version(ours, mission)
            cost = []
            for coarser in (0, 1):
                cz, cost_tiles = native_tiles(ours, f"/missions/{mission}/tilejson.json", coarser)
                cost_paths = [
                    (f"/missions/{mission}/tiles/WebMercatorQuad/{cz}/{x}/{y}.png?layer=cost", {})
                    for x, y in shuffled(cost_tiles, 3 + coarser)
                ]
                cost.append((cz, timed(ours, cost_paths, args, f"cost-z{cz}")))
            version_after = model_version(ours, mission)

        url = f"file://{cog}"
        with uvicorn_server("titiler.application.main:app", {}) as titiler:

            def tt(path: str) -> str:
                return path.replace(f"/scenes/{SCENE}/tiles", "/cog/tiles") + f"?url={url}"

            ref_cold = timed(titiler, [(tt(p), h) for p, h in first], args)
            ref_warm = timed(titiler, [(tt(p), h) for p, h in again], args)
            ref_verify = [titiler.get(tt(p))[2] for p, _ in first[:VERIFY_TILES]]

    hits = after["tiles", "hit"] - before["tiles", "hit"]
    misses = after["tiles", "miss"] - before["tiles", "miss"]
    rows += speed_rows(f"imagery z{z} uncached", cold, ref_cold, 0)
    rows += speed_rows(f"imagery z{z} repeat (tile cache)", warm, ref_warm, 0)
    rows += speed_rows(f"imagery z{z} If-None-Match → 304", not_modified, ref_warm, 0)
    for cz, result in cost:
        rows += speed_rows(f"cost z{cz} uncached", result, None, TARGETS["cost_per_s"])
    rows += [
        ("imagery uncached: failed responses", failures(cold), failures(ref_cold), ""),
        ("imagery repeat: failed responses", failures(warm), failures(ref_warm), ""),
        ("imagery 304 pass: not 304", failures(not_modified, 304), "(no ETag)", ""),
        *[(f"cost z{cz}: failed responses", failures(r), "", "") for cz, r in cost],
        ("imagery repeat: tile cache hit rate", f"{hits / max(hits + misses, 1):.1%}", "", ""),
        ("cost passes: model version before → after", f"{version} → {version_after}", "", ""),
        (
            f"imagery: pixels equal to TiTiler's ({VERIFY_TILES} tiles)",
            f"{pixel_agreement(verify, ref_verify):.2%}",
            "",
            "",
        ),
    ]
    print_table(
        f"Map tiles over HTTP, {SCENE} ({scene.grid.width}×{scene.grid.height} px, "
        f"{len(tiles)} tiles at native z{z}): {args.threads} keep-alive clients, at most "
        f"{args.max_requests} requests or {args.max_seconds:g} s per pass; reference: stock "
        "TiTiler on the same COG (cost tiles: the target rate); ratio = ours' speed-up. "
        f"Targets: ≥{TARGETS['titiler_ratio']:g}× TiTiler uncached, "
        f"≥{TARGETS['cached_per_s']:,.0f}/s cached or 304, "
        f"≥{TARGETS['cost_per_s']:g} cost tiles/s",
        rows,
    )
    if version_after != version:
        raise SystemExit(f"model version changed during the cost passes: {version_after}")


if __name__ == "__main__":
    main()
