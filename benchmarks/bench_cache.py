"""Random window reads through the paging cache: reads/s cold and warm, and hit rate.

Ours: `tiles.reader.RasterReader.read` through a `BlockCache` (decoded 512-px blocks).
Reference: rasterio's own windowed read (`DatasetReader.read(window=…, boundless=True)`) of
the same windows on one open dataset, GDAL's block cache capped as in the package.
Windows of 256×256 px at seeded random positions over the Autzen scene (15 Mpx, RGB COG),
some crossing the scene edge. Cold: empty cache, the first pass over the windows;
warm: the same windows again with a budget that holds the scene.

Run: .venv/bin/python benchmarks/bench_cache.py
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import rasterio
from rasterio.windows import Window

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED_DATA, print_table

from mollsvc.service.scenes import ingest
from tiles.cache import BlockCache
from tiles.ingest import InputRaster
from tiles.reader import RasterReader
from tiles.store import SceneStore

N_READS = 2000
SIZE = 256


def windows(width: int, height: int, n: int, seed: int = 0) -> list[Window]:
    rng = np.random.default_rng(seed)
    cols = rng.integers(-SIZE // 2, width - SIZE // 2, n)
    rows = rng.integers(-SIZE // 2, height - SIZE // 2, n)
    return [Window(int(c), int(r), SIZE, SIZE) for c, r in zip(cols, rows, strict=True)]


def time_reads(read, wins: list[Window]) -> float:
    start = time.perf_counter()
    for w in wins:
        read(w)
    return len(wins) / (time.perf_counter() - start)


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        store = SceneStore(tmp)
        scene = ingest(
            store,
            "autzen",
            [InputRaster("image", SHARED_DATA / "autzen" / "autzen.jpg")],
            features=False,
        )
        path = scene.path("image")
        grid = scene.grid
        wins = windows(grid.width, grid.height, N_READS)
        reader = RasterReader(path, BlockCache(1 << 30))
        cold = time_reads(reader.read, wins)
        cold_stats = reader.cache.stats()
        warm = time_reads(reader.read, wins)
        warm_stats = reader.cache.stats()
        small = RasterReader(path, BlockCache(32 << 20))
        bounded = time_reads(small.read, wins)
        small_stats = small.cache.stats()
        with rasterio.open(path) as ds:
            ref = time_reads(lambda w: ds.read(window=w, boundless=True, masked=True), wins)
            ref_again = time_reads(lambda w: ds.read(window=w, boundless=True, masked=True), wins)
    warm_hits = (warm_stats.hits - cold_stats.hits) / max(
        1, warm_stats.hits + warm_stats.misses - cold_stats.hits - cold_stats.misses
    )
    rows = [
        ("cold, reads/s", f"{cold:.0f}", f"{ref:.0f}", f"{cold / ref:.1f}×"),
        ("  hit rate (block requests)", f"{cold_stats.hit_rate:.1%}", "", ""),
        ("warm, reads/s", f"{warm:.0f}", f"{ref_again:.0f}", f"{warm / ref_again:.1f}×"),
        ("  hit rate", f"{warm_hits:.1%}", "", ""),
        (
            "32 MiB budget, reads/s",
            f"{bounded:.0f}",
            f"{ref_again:.0f}",
            f"{bounded / ref_again:.1f}×",
        ),
        ("  hit rate / evictions", f"{small_stats.hit_rate:.1%} / {small_stats.evictions}", "", ""),
        ("  max bytes held / budget", f"{small_stats.bytes >> 20} / 32 MiB", "", ""),
    ]
    print_table(
        f"Random {SIZE}×{SIZE} window reads, Autzen RGB COG ({grid.width}×{grid.height}), "
        f"{N_READS} reads; reference: rasterio boundless windowed read",
        rows,
    )


if __name__ == "__main__":
    main()
