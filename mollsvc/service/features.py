"""Computing a scene's feature stack block by block with halos, and storing it as a COG.

Memory depends on the block size and the cache budget, not on the scene size: each block
is read with a halo of context (real pixels inside the scene, reflected ones outside), its
features computed exactly, the halo cropped, and the core written. Two threads compute
blocks (OpenCV and the numba kernels release the GIL) while the caller's thread hands them,
in order, to the COG writer, whose own threads compress tiles meanwhile. A block is computed
in two jobs: its raw features (which need only the inputs and parameters), then its stack
(which needs the fitted ranges and mixture); so when a feature set is fitted and applied in
one go, the first blocks' raw features are computed while the mixture fits.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from itertools import islice

import cv2
import numpy as np
from rasterio.windows import Window

from mollsvc.features import (
    BlockInputs,
    FeatureParams,
    FeatureSet,
    MixtureModel,
    feature_stack,
    ranges_from_samples,
    raw_feature_names,
    raw_features,
)
from mollsvc.features.colour import to_unit_float
from mollsvc.features.elevation import fill_missing
from mollsvc.features.featureset import rescale
from mollsvc.features.mixture import one_blas_thread
from mollsvc.features.texture import load_kernels
from tiles.cog import COG_BLOCK, CogWriter
from tiles.errors import InvalidInput
from tiles.ingest import NIR_BAND
from tiles.memory import retain_freed_memory
from tiles.store import Layer, Scene

Progress = Callable[[float, str], None]

# Features are in [-1, 1]: int8 steps of 1/127 (≈0.008) are far below their noise.
FEATURE_SCALE = 1.0 / 127.0
FEATURE_NODATA = -128
INPUT_LAYERS = ("image", "bw", "dem", "dsm", "dtm")
FIT_WINDOW = 96
FIT_WINDOWS = 64


def _no_progress(fraction: float, message: str) -> None:
    pass


def _tune_for_blocks() -> None:
    """Blocks run in parallel on our own threads: OpenCV's thread pool on top of them
    oversubscribes the cores (measured 70 → 58 ms per block with it off), and freed block
    temporaries are kept for reuse (`tiles.memory`). Both are process-wide settings."""
    cv2.setNumThreads(1)
    retain_freed_memory()


def feature_layer_name(featureset_id: str) -> str:
    return f"features-{featureset_id}"


def scene_inputs(scene: Scene) -> tuple[str, ...]:
    """The inputs of a scene that features are computed from: its input layers, and "nir"
    after "image" when the colour imagery has a near-infrared band."""
    inputs = [k for k in INPUT_LAYERS if k in scene.layers]
    if "image" in inputs and NIR_BAND in scene.layers["image"].bands:
        inputs.insert(inputs.index("image") + 1, "nir")
    return tuple(inputs)


def read_reflected(scene: Scene, layer: str, window: Window) -> np.ma.MaskedArray:
    """A window of a layer; the part outside the scene is the scene's mirror image.

    Reflection (numpy 'reflect', edge pixel not repeated) keeps filters near the scene edge
    the same whether the scene is processed whole or in blocks.
    """
    grid = scene.grid
    col0, row0 = int(window.col_off), int(window.row_off)
    col1, row1 = col0 + int(window.width), row0 + int(window.height)
    c0, r0 = max(col0, 0), max(row0, 0)
    c1, r1 = min(col1, grid.width), min(row1, grid.height)
    inner = scene.read(layer, Window(c0, r0, c1 - c0, r1 - r0))
    pad = ((0, 0), (r0 - row0, row1 - r1), (c0 - col0, col1 - c1))
    if not any(p for axis in pad for p in axis):
        return inner
    data = np.pad(np.ma.getdata(inner), pad, mode="reflect")
    mask = np.pad(np.ma.getmaskarray(inner), pad, mode="reflect")
    return np.ma.MaskedArray(data, mask=mask)


def read_block_inputs(scene: Scene, window: Window, inputs: tuple[str, ...]) -> BlockInputs:
    """The inputs of one (haloed) window, converted to the units features expect."""
    layers: dict[str, np.ndarray] = {}
    valid = np.ones((int(window.height), int(window.width)), bool)
    for name in inputs:
        if name == "nir":  # a band of the image layer, read with it
            continue
        block = read_reflected(scene, name, window)
        valid &= ~np.ma.getmaskarray(block).any(axis=0)
        data = np.ma.getdata(block)
        if name == "image":
            layers["rgb"] = to_unit_float(data[:3])
            if "nir" in inputs:
                layers["nir"] = to_unit_float(data[scene.layers["image"].bands.index(NIR_BAND)])
        elif name == "bw":
            layers["bw"] = to_unit_float(data[0])
        else:
            filled, finite = fill_missing(np.where(np.ma.getmaskarray(block[0]), np.nan, data[0]))
            layers[name] = filled
            valid &= finite
    return BlockInputs(valid=valid, **layers)


def _fit_windows(scene: Scene, seed: int) -> list[Window]:
    grid = scene.grid
    size_r, size_c = min(FIT_WINDOW, grid.height), min(FIT_WINDOW, grid.width)
    rng = np.random.default_rng(seed)
    n = min(FIT_WINDOWS, max(1, (grid.height * grid.width) // (size_r * size_c)))
    rows = rng.integers(0, grid.height - size_r + 1, n)
    cols = rng.integers(0, grid.width - size_c + 1, n)
    return [Window(int(c), int(r), size_c, size_r) for r, c in zip(rows, cols, strict=True)]


def _fit_inputs(scene: Scene) -> tuple[str, ...]:
    inputs = scene_inputs(scene)
    if not inputs:
        raise InvalidInput(
            f"scene {scene.name!r} has neither imagery nor elevation to compute features from"
        )
    return inputs


def _fit_samples(
    scene: Scene,
    params: FeatureParams,
    inputs: tuple[str, ...],
    pool: ThreadPoolExecutor,
    progress: Progress,
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray, np.ndarray]:
    """The reproducible subsample a feature set is fitted on: `FIT_WINDOWS` windows of
    `FIT_WINDOW` px at seeded positions, then `params.mixture_samples` valid pixels drawn
    (seeded) from them. Returns raw feature names, their (low, high) ranges, and the
    samples rescaled with them (n, k_raw) float32."""
    resolution = scene.grid.resolution
    halo = params.halo_px(resolution)
    windows = _fit_windows(scene, params.seed)
    per_window = -(-params.mixture_samples // len(windows))

    def read(w: Window) -> BlockInputs:
        haloed = Window(w.col_off - halo, w.row_off - halo, w.width + 2 * halo, w.height + 2 * halo)
        return read_block_inputs(scene, haloed, inputs)

    def sample(i: int, read_inputs: Future) -> np.ndarray:
        block = read_inputs.result()
        raw = raw_features(block, params, resolution)[:, halo:-halo, halo:-halo]
        pixels = raw[:, block.valid[halo:-halo, halo:-halo]].T
        rng = np.random.default_rng([params.seed, i])
        take = rng.choice(len(pixels), min(per_window, len(pixels)), replace=False)
        return pixels[np.sort(take)]

    chunks = []
    reads = [pool.submit(read, w) for w in windows]  # decoding imagery releases the GIL…
    load_kernels()  # …while the compiled kernels load here (first use in a process: ~0.3 s)
    for i, pixels in enumerate(pool.map(sample, range(len(windows)), reads)):
        if len(pixels):
            chunks.append(pixels)
        progress((i + 1) / len(windows), "sampling features")
    if not chunks:
        raise InvalidInput(f"scene {scene.name!r} has no valid pixels to fit features on")
    samples = np.concatenate(chunks).astype(np.float64)
    low, high = ranges_from_samples(samples, params.range_percentiles)
    scaled = rescale(samples.T.astype(np.float32), low, high).T
    return raw_feature_names(inputs, params), low, high, scaled


def _fitted_set(
    params: FeatureParams,
    inputs: tuple[str, ...],
    names: tuple[str, ...],
    low: np.ndarray,
    high: np.ndarray,
    scaled: np.ndarray,
) -> FeatureSet:
    """The feature set of `_fit_samples`' result: the mixture fitted on the samples."""
    mixture = MixtureModel.fit(scaled, params.mixture_components, params.seed)
    return FeatureSet(params, inputs, names, low, high, mixture)


def fit_feature_set(
    scene: Scene,
    params: FeatureParams | None = None,
    *,
    workers: int = 2,
    progress: Progress = _no_progress,
) -> FeatureSet:
    """Fit rescale ranges and the mixture on a reproducible subsample of the scene
    (`_fit_samples`). `fit_and_compute_features` fits the same set and also computes it."""
    _tune_for_blocks()
    inputs = _fit_inputs(scene)
    params = (params or FeatureParams()).for_inputs(inputs)
    with one_blas_thread(), ThreadPoolExecutor(workers, thread_name_prefix="fit") as pool:
        return _fitted_set(params, inputs, *_fit_samples(scene, params, inputs, pool, progress))


def _block_raw(
    scene: Scene, params: FeatureParams, inputs: tuple[str, ...], haloed: Window
) -> tuple[np.ndarray, np.ndarray]:
    """Raw features (k_raw, rows, cols) and validity of one haloed block: they depend on the
    inputs and parameters only, not on the fitted ranges or mixture."""
    block = read_block_inputs(scene, haloed, inputs)
    return raw_features(block, params, scene.grid.resolution), block.valid


def _block_stack(raw_block: Future, featureset: FeatureSet, core: Window, halo: int) -> np.ndarray:
    """The stored (int8) stack of one block's core from its raw features (a `_block_raw`
    future, submitted to the same pool earlier, so waiting on it cannot deadlock)."""
    raw, valid = raw_block.result()
    rows = slice(halo, halo + int(core.height))
    cols = slice(halo, halo + int(core.width))
    stored = _quantise(feature_stack(raw[:, rows, cols], featureset))
    valid = valid[rows, cols]
    if not valid.all():
        np.copyto(stored, np.int8(FEATURE_NODATA), where=~valid)  # 5× a boolean index
    return stored


def _quantise(stack: np.ndarray) -> np.ndarray:
    """Stack (k, rows, cols) float32 in [-1, 1] → int8 steps of `FEATURE_SCALE`, rounded half
    to even (as np.rint), in one saturating OpenCV pass."""
    flat = stack.reshape(-1, stack.shape[-1])
    return cv2.multiply(flat, 1.0 / FEATURE_SCALE, dtype=cv2.CV_8S).reshape(stack.shape)


# Raw features of this many blocks may be computed ahead of the fitted mixture (~8 MiB each
# for a 512-px block of 7 raw features): they occupy the core the mixture fit leaves idle.
RAW_AHEAD_OF_FIT = 8


def compute_features(
    scene: Scene,
    featureset: FeatureSet,
    *,
    workers: int = 2,
    progress: Progress = _no_progress,
) -> Layer:
    """Compute and store `featureset`'s stack for `scene` (int8, value = stored / 127).

    Returns the layer, recorded in the scene manifest as `features-<featureset id>`. A set
    without "nir" applies to 4-band imagery too (its NIR band is then not read).
    """
    have = scene_inputs(scene)
    missing = [k for k in featureset.inputs if k not in have]
    if missing or set(have) - set(featureset.inputs) - {"nir"}:
        raise InvalidInput(
            f"feature set {featureset.id} needs layers {', '.join(featureset.inputs)}; "
            f"scene {scene.name!r} has {', '.join(have)}"
        )
    _tune_for_blocks()
    with (
        one_blas_thread(),
        ThreadPoolExecutor(workers, thread_name_prefix="features") as pool,
    ):
        fitted: Future = Future()
        fitted.set_result(featureset)
        return _compute(
            scene, featureset.params, featureset.inputs, fitted, pool, workers, progress
        )


def fit_and_compute_features(
    scene: Scene,
    params: FeatureParams | None = None,
    *,
    workers: int = 2,
    progress: Progress = _no_progress,
) -> tuple[FeatureSet, Layer]:
    """`fit_feature_set` then `compute_features`, overlapped: while the mixture fits (one
    core), the other computes the raw features of the first blocks, which do not depend on
    the fit. Same feature set and layer as the two calls in turn."""
    _tune_for_blocks()
    inputs = _fit_inputs(scene)
    params = (params or FeatureParams()).for_inputs(inputs)
    with one_blas_thread(), ThreadPoolExecutor(workers, thread_name_prefix="features") as pool:
        sampled = _fit_samples(scene, params, inputs, pool, lambda f, m: progress(0.1 * f, m))
        fitted = pool.submit(_fitted_set, params, inputs, *sampled)
        layer = _compute(
            scene, params, inputs, fitted, pool, workers, lambda f, m: progress(0.1 + 0.9 * f, m)
        )
        return fitted.result(), layer


def _compute(
    scene: Scene,
    params: FeatureParams,
    inputs: tuple[str, ...],
    fitted: Future,
    pool: ThreadPoolExecutor,
    workers: int,
    progress: Progress,
) -> Layer:
    """The block pipeline: raw features of each block (up to `RAW_AHEAD_OF_FIT` ahead while
    `fitted` — a FeatureSet future — is pending), then its stack, handed in order to the COG
    writer. At most a few blocks are in flight, so memory does not grow with the scene.

    Every stack job waits on a raw job submitted to the same pool before it, so pool threads
    never wait on work queued behind them.
    """
    grid = scene.grid
    halo = params.halo_px(grid.resolution)
    blocks = list(grid.blocks(COG_BLOCK, halo))
    to_read = iter(blocks)
    raws: deque[Future] = deque()

    def read_ahead(count: int) -> None:
        for _, haloed in islice(to_read, max(0, count - len(raws))):
            raws.append(pool.submit(_block_raw, scene, params, inputs, haloed))

    read_ahead(RAW_AHEAD_OF_FIT)
    featureset: FeatureSet = fitted.result()
    name = feature_layer_name(featureset.id)
    names = featureset.names
    in_flight = 2 * workers
    with CogWriter(
        scene.folder / f"{name}.tif",
        grid,
        len(names),
        np.int8,
        nodata=FEATURE_NODATA,
        descriptions=names,
        scales=[FEATURE_SCALE] * len(names),
        offsets=[0.0] * len(names),
    ) as writer:
        stacks: deque[tuple[Window, Future]] = deque()
        written = 0

        def write_oldest() -> None:
            nonlocal written
            core, stack = stacks.popleft()
            writer.write(core, stack.result())
            written += 1
            progress(written / len(blocks), "computing features")

        for core, _ in blocks:
            read_ahead(in_flight)
            stacks.append((core, pool.submit(_block_stack, raws.popleft(), featureset, core, halo)))
            if len(stacks) >= in_flight:
                write_oldest()
        while stacks:
            write_oldest()
        progress(1.0, "writing feature COG")
    layer = Layer(name, f"{name}.tif", "features", names, featureset.id)
    scene.add_layer(layer)
    return layer
