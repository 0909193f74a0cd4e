"""Full feature stack over the Autzen ortho (14.2 Mpx source, 15.2 Mpx once warped to UTM):
Mpx/s end to end and peak RSS.

Ours: `mollsvc.service.features.fit_and_compute_features`, as ingest runs it (fit on a
subsample; blockwise with halos on 2 threads, the first blocks' raw features computed while
the mixture fits; stored as an int8 COG). Reference: the straightforward whole-image
implementation — the same features with cv2 filters (Gabor by 2-D `cv2.filter2D`) and scikit-learn
`GaussianMixture.predict_proba` on every pixel, in memory, nothing written.
Peak RSS of ours is measured in a fresh process per case, on the scene and on the scene
tiled 2×2 (4× larger): it should stay flat. Each fresh process then computes the stack once
more with a new block cache: the cost per scene of a long-running worker, whose compiled
kernels are already loaded (the first call in a process spends ~0.3 s importing numba's
typing and lowering registries).

Ours runs `--repeat` times (default 3, each in a fresh process); the table gives the run
with the median end-to-end time and the range over all runs, and the share of CPU time the
host stole from this virtual machine during each (other guests' load: it slows every run).

Run: .venv/bin/python benchmarks/bench_features.py [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.windows import Window

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import SHARED_DATA, cpu_times, peak_rss_mb, print_table, steal_share

AUTZEN = SHARED_DATA / "autzen" / "autzen.jpg"
CACHE_MB = 64


def _ingest(data_dir: Path, name: str, image: Path) -> None:
    from mollsvc.service.scenes import ingest
    from tiles.cache import BlockCache
    from tiles.ingest import InputRaster
    from tiles.store import SceneStore

    ingest(
        SceneStore(data_dir, BlockCache(CACHE_MB << 20)),
        name,
        [InputRaster("image", image)],
        features=False,
    )


def _tile_2x2(src_path: Path, out: Path) -> None:
    """The source image repeated 2×2 (4× the pixels), same pixel size, written by blocks."""
    with rasterio.open(src_path) as src:
        profile = dict(
            driver="GTiff",
            width=src.width * 2,
            height=src.height * 2,
            count=3,
            dtype="uint8",
            crs=src.crs,
            tiled=True,
            blockxsize=512,
            blockysize=512,
            transform=src.transform,
        )
        with rasterio.open(out, "w", **profile) as dst:
            for row in range(0, src.height, 1024):
                h = min(1024, src.height - row)
                strip = src.read(window=Window(0, row, src.width, h))
                for dy in (0, src.height):
                    for dx in (0, src.width):
                        dst.write(strip, window=Window(dx, row + dy, src.width, h))


def run_ours(data_dir: str, name: str) -> dict:
    """Child process: fit + compute + store the feature stack; report timings and peak RSS."""
    from mollsvc.service.features import fit_and_compute_features
    from tiles.cache import BlockCache
    from tiles.store import SceneStore

    scene = SceneStore(data_dir, BlockCache(CACHE_MB << 20)).open(name)
    rss_before = peak_rss_mb()
    marks = {}

    def progress(fraction: float, message: str) -> None:
        now = time.perf_counter() - start
        if message.startswith("sampling"):
            marks["sampling"] = now
        if message.startswith("writing") and "blocks" not in marks:
            marks["blocks"] = now
            marks["rss_blocks_mb"] = peak_rss_mb()

    start = time.perf_counter()
    fit_and_compute_features(scene, progress=progress)
    total = time.perf_counter() - start
    mpx = scene.grid.width * scene.grid.height / 1e6
    # again in this process, with a new (cold) block cache: what a long-running worker pays
    # per scene once its compiled kernels are loaded
    scene = SceneStore(data_dir, BlockCache(CACHE_MB << 20)).open(name)
    start = time.perf_counter()
    fit_and_compute_features(scene)
    warm = time.perf_counter() - start
    return {
        "mpx": mpx,
        "seconds": total,
        "warm_seconds": warm,
        "sampling_s": marks["sampling"],
        "blocks_s": marks["blocks"],
        "peak_rss_mb": peak_rss_mb(),
        "rss_before_mb": rss_before,
        "rss_after_blocks_mb": marks["rss_blocks_mb"],
    }


def run_reference(data_dir: str, name: str) -> dict:
    """Child process: the whole-image implementation on the same scene image."""
    from sklearn.mixture import GaussianMixture

    from mollsvc.features.featureset import FeatureParams, ranges_from_samples, rescale
    from mollsvc.features.texture import gabor_kernels
    from tiles.store import SceneStore

    scene = SceneStore(data_dir).open(name)
    params = FeatureParams()
    with rasterio.open(scene.path("image")) as ds:
        rgb8 = ds.read([1, 2, 3])
        valid = ds.dataset_mask() > 0
    start = time.perf_counter()
    rgb = np.moveaxis(rgb8, 0, -1).astype(np.float32) / 255.0
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    hue = np.deg2rad(hsv[..., 0])
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    res = scene.grid.resolution
    best = np.zeros_like(grey)
    for k in gabor_kernels(params.gabor_wavelength_px(res), params.gabor_orientations):
        re = cv2.filter2D(grey, cv2.CV_32F, np.flip(k.real).astype(np.float32))
        im = cv2.filter2D(grey, cv2.CV_32F, np.flip(k.imag).astype(np.float32))
        np.maximum(best, cv2.magnitude(re, im), out=best)
    w = params.window_px(res)
    mean = cv2.blur(grey, (w, w))
    std = np.sqrt(np.maximum(cv2.blur(grey * grey, (w, w)) - mean * mean, 0))
    raw = np.stack([np.sin(hue), np.cos(hue), hsv[..., 1], hsv[..., 2], best, mean, std])
    pixels = raw[:, valid]
    rng = np.random.default_rng(0)
    sample = pixels[:, rng.choice(pixels.shape[1], params.mixture_samples, replace=False)].T
    low, high = ranges_from_samples(sample, params.range_percentiles)
    scaled = rescale(raw.reshape(7, -1), low, high).T
    gmm = GaussianMixture(6, covariance_type="full", random_state=0).fit(
        rescale(sample.T.astype(np.float32), low, high).T
    )
    memberships = gmm.predict_proba(scaled)
    seconds = time.perf_counter() - start
    del memberships
    return {"mpx": grey.size / 1e6, "seconds": seconds, "peak_rss_mb": peak_rss_mb()}


def _child(kind: str, data_dir: Path, name: str) -> dict:
    """One run in a fresh process; adds the share of CPU time the host stole meanwhile."""
    before = cpu_times()
    out = subprocess.run(
        [sys.executable, __file__, "--child", kind, str(data_dir), name],
        check=True,
        capture_output=True,
        text=True,
    )
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["steal"] = steal_share(before, cpu_times())
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs of ours (median reported)")
    repeat = max(1, parser.parse_args().repeat)
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp) / "data"
        _ingest(data_dir, "autzen", AUTZEN)
        big = Path(tmp) / "autzen_2x2.tif"
        _tile_2x2(AUTZEN, big)
        _ingest(data_dir, "autzen4x", big)
        runs = sorted(
            (_child("ours", data_dir, "autzen") for _ in range(repeat)), key=lambda r: r["seconds"]
        )
        ours = runs[len(runs) // 2]
        ours4 = _child("ours", data_dir, "autzen4x")
        ref = _child("reference", data_dir, "autzen")
    rate, rate_ref = ours["mpx"] / ours["seconds"], ref["mpx"] / ref["seconds"]
    compute_rate = ours["mpx"] / ours["blocks_s"]
    rows = [
        (
            f"end to end, Mpx/s ({ours['mpx']:.1f} Mpx)",
            f"{rate:.2f}",
            f"{rate_ref:.2f}",
            f"{rate / rate_ref:.1f}×",
        ),
        (
            "  sampling + mixture + blocks only, Mpx/s",
            f"{compute_rate:.2f}",
            f"{rate_ref:.2f}",
            f"{compute_rate / rate_ref:.1f}×",
        ),
        (
            "  seconds: sampling / mixture fit + blocks / COG",
            f"{ours['sampling_s']:.2f} / {ours['blocks_s'] - ours['sampling_s']:.2f}"
            f" / {ours['seconds'] - ours['blocks_s']:.2f}",
            f"{ref['seconds']:.2f}",
            "",
        ),
        (
            f"  end to end over {repeat} runs, Mpx/s",
            f"{ours['mpx'] / runs[-1]['seconds']:.2f}–{ours['mpx'] / runs[0]['seconds']:.2f}",
            "",
            f"median {statistics.median(ours['mpx'] / r['seconds'] for r in runs):.2f}",
        ),
        (
            "  second scene in the same process (kernels loaded), Mpx/s",
            f"{ours['mpx'] / ours['warm_seconds']:.2f}",
            f"{rate_ref:.2f}",
            f"{ours['mpx'] / ours['warm_seconds'] / rate_ref:.1f}×",
        ),
        (
            "  CPU stolen by the host: median run / all runs / reference",
            f"{ours['steal']:.0%} / {min(r['steal'] for r in runs):.0%}–"
            f"{max(r['steal'] for r in runs):.0%}",
            f"{ref['steal']:.0%}",
            "",
        ),
        ("4× scene end to end, Mpx/s", f"{ours4['mpx'] / ours4['seconds']:.2f}", "", ""),
        (
            "peak RSS MiB, scene",
            f"{ours['peak_rss_mb']:.0f}",
            f"{ref['peak_rss_mb']:.0f}",
            f"{ours['peak_rss_mb'] / ref['peak_rss_mb']:.2f}",
        ),
        (
            "peak RSS MiB, 4× scene",
            f"{ours4['peak_rss_mb']:.0f}",
            "",
            f"{ours4['peak_rss_mb'] / ours['peak_rss_mb']:.2f} of 1×",
        ),
    ]
    print_table(
        f"Feature stack, Autzen ortho ({ours['mpx']:.1f} Mpx; cache {CACHE_MB} MiB; "
        "reference: whole-image cv2 + sklearn predict_proba)",
        rows,
    )


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        fn = run_ours if sys.argv[2] == "ours" else run_reference
        print(json.dumps(fn(sys.argv[3], sys.argv[4])))
    else:
        main()
