"""The paging cache and window reads through it, against rasterio reads of the whole file.

The test raster is a real Dubai satellite image written as a tiled GeoTIFF with 64-px blocks
(644×797 px: partial blocks at the right and bottom edges) and nodata 0.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
from affine import Affine
from rasterio.crs import CRS
from rasterio.windows import Window

from tiles.cache import BlockCache, array_nbytes
from tiles.reader import RasterReader

BLOCK = 64
BANDS = 3
FULL_BLOCK_BYTES = BANDS * BLOCK * BLOCK * 2  # uint8 data + bool mask, per band


def held_bytes(whole: np.ma.MaskedArray, block_row: int, block_col: int) -> int:
    """Bytes the cache should count for one decoded block, from rasterio's own masked read:
    the uint8 pixels, and the mask — one band of it when every band's mask is the same."""
    rows = slice(block_row * BLOCK, (block_row + 1) * BLOCK)
    cols = slice(block_col * BLOCK, (block_col + 1) * BLOCK)
    mask = np.ma.getmaskarray(whole)[:, rows, cols]
    shared = bool((mask[1:] == mask[0]).all())
    return mask.size + (mask[0].size if shared else mask.size)


@pytest.fixture(scope="module")
def tiled(shared_data, tmp_path_factory) -> tuple[Path, np.ma.MaskedArray]:
    """(path, whole raster read by rasterio, masked) of a 64-px tiled GeoTIFF of real pixels."""
    with rasterio.open(shared_data / "dubai" / "tile_1" / "images" / "image_part_001.jpg") as ds:
        pixels = ds.read()
    pixels[:, 300:310, 400:420] = 0  # a patch of no data inside a block
    path = tmp_path_factory.mktemp("tiled") / "dubai_tiled.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=pixels.shape[2],
        height=pixels.shape[1],
        count=BANDS,
        dtype="uint8",
        crs=CRS.from_epsg(32640),
        transform=Affine(0.5, 0, 300000.0, 0, -0.5, 2800000.0),
        nodata=0,
        tiled=True,
        blockxsize=BLOCK,
        blockysize=BLOCK,
    ) as out:
        out.write(pixels)
    with rasterio.open(path) as ds:
        assert ds.block_shapes[0] == (BLOCK, BLOCK)
        whole = ds.read(masked=True)
    assert np.ma.getmaskarray(whole).any()
    return path, whole


def expected_window(whole: np.ma.MaskedArray, window: Window, fill: float = 0) -> tuple:
    """(data, mask) of `window` of the whole array, outside the raster filled and masked."""
    col, row, width, height = (int(v) for v in window.flatten())
    _, rows, cols = whole.shape
    data = np.full((whole.shape[0], height, width), fill, whole.dtype)
    mask = np.ones(data.shape, bool)
    r0, r1, c0, c1 = max(row, 0), min(row + height, rows), max(col, 0), min(col + width, cols)
    if r0 < r1 and c0 < c1:
        dst = (slice(None), slice(r0 - row, r1 - row), slice(c0 - col, c1 - col))
        data[dst] = np.ma.getdata(whole)[:, r0:r1, c0:c1]
        mask[dst] = np.ma.getmaskarray(whole)[:, r0:r1, c0:c1]
    return data, mask


def assert_read_equals(got: np.ma.MaskedArray, whole: np.ma.MaskedArray, window: Window) -> None:
    data, mask = expected_window(whole, window)
    np.testing.assert_array_equal(np.ma.getmaskarray(got), mask)
    np.testing.assert_array_equal(np.ma.getdata(got), data)


def blocks_touched(window: Window, height: int, width: int) -> int:
    """Number of 64-px blocks a window crosses inside a raster of that size."""
    col, row, w, h = (int(v) for v in window.flatten())
    r0, r1, c0, c1 = max(row, 0), min(row + h, height), max(col, 0), min(col + w, width)
    if r0 >= r1 or c0 >= c1:
        return 0
    return ((r1 - 1) // BLOCK - r0 // BLOCK + 1) * ((c1 - 1) // BLOCK - c0 // BLOCK + 1)


def random_window(rng: np.random.Generator, height: int, width: int, margin: int = 40) -> Window:
    w, h = (int(v) for v in rng.integers(1, 150, 2))
    col = int(rng.integers(-margin - w, width + margin))
    row = int(rng.integers(-margin - h, height + margin))
    return Window(col, row, w, h)


@pytest.mark.parametrize(
    "window",
    [
        Window(10, 10, 20, 20),  # inside one block
        Window(50, 60, 100, 30),  # crossing block boundaries
        Window(0, 0, 797, 644),  # everything
        Window(390, 290, 40, 30),  # around the no-data patch
        Window(-20, -10, 50, 40),  # partly outside, upper left
        Window(770, 620, 60, 50),  # partly outside, lower right (partial edge blocks)
        Window(-5, 100, 807, 3),  # wider than the raster
    ],
    ids=["one-block", "crossing", "whole", "nodata", "upper-left-out", "lower-right-out", "wide"],
)
def test_window_read_through_cache_equals_rasterio_slice(tiled, window):
    path, whole = tiled
    reader = RasterReader(path, BlockCache(1 << 24))
    got = reader.read(window)
    assert got.dtype == np.uint8 and got.shape == (BANDS, int(window.height), int(window.width))
    assert_read_equals(got, whole, window)


def test_window_read_equals_rasterio_boundless_read(tiled):
    path, _ = tiled
    reader = RasterReader(path, BlockCache(1 << 24))
    with rasterio.open(path) as ds:
        for window in (Window(-30, -30, 200, 90), Window(700, 600, 150, 100)):
            ref = ds.read(window=window, boundless=True, masked=True)
            got = reader.read(window)
            np.testing.assert_array_equal(np.ma.getmaskarray(got), np.ma.getmaskarray(ref))
            np.testing.assert_array_equal(got.compressed(), ref.compressed())


@pytest.mark.parametrize("window", [Window(-100, -100, 50, 50), Window(900, 0, 10, 10)])
def test_window_wholly_outside_is_masked_nodata_and_reads_no_block(tiled, window):
    path, _ = tiled
    cache = BlockCache(1 << 24)
    got = RasterReader(path, cache).read(window)
    assert np.ma.getmaskarray(got).all()
    np.testing.assert_array_equal(np.ma.getdata(got), 0)  # the raster's nodata
    stats = cache.stats()
    assert (stats.hits, stats.misses, stats.entries) == (0, 0, 0)


def test_band_selection_reads_the_requested_bands_in_order(tiled):
    path, whole = tiled
    window = Window(100, 120, 70, 80)
    got = RasterReader(path, BlockCache(1 << 24)).read(window, bands=[2, 0])
    data, mask = expected_window(whole[[2, 0]], window)
    np.testing.assert_array_equal(np.ma.getdata(got), data)
    np.testing.assert_array_equal(np.ma.getmaskarray(got), mask)


def test_hit_and_miss_counts_of_scripted_reads(tiled):
    path, whole = tiled
    cache = BlockCache(1 << 24)
    reader = RasterReader(path, cache)
    reader.read(Window(10, 10, 20, 20))  # block (0, 0)
    assert (cache.stats().hits, cache.stats().misses) == (0, 1)
    reader.read(Window(60, 60, 10, 10))  # blocks (0,0) (0,1) (1,0) (1,1)
    assert (cache.stats().hits, cache.stats().misses) == (1, 4)
    reader.read(Window(0, 0, 128, 128))  # the same four blocks
    stats = cache.stats()
    assert (stats.hits, stats.misses, stats.evictions, stats.entries) == (5, 4, 0, 4)
    assert stats.bytes == sum(held_bytes(whole, r, c) for r in (0, 1) for c in (0, 1))
    assert stats.hit_rate == pytest.approx(5 / 9)


def test_preload_reads_every_block_once_and_reads_then_hit(tiled):
    path, whole = tiled
    cache = BlockCache(1 << 26)
    reader = RasterReader(path, cache)
    reader.preload()
    rows, cols = -(-whole.shape[1] // BLOCK), -(-whole.shape[2] // BLOCK)
    stats = cache.stats()
    assert (stats.misses, stats.hits, stats.entries) == (rows * cols, 0, rows * cols)
    blocks = [(r, c) for r in range(rows) for c in range(cols)]
    assert stats.bytes == sum(held_bytes(whole, r, c) for r, c in blocks)
    # the estimate counts one mask band per block: exact where every block shares its mask
    assert reader.decoded_bytes() == whole.shape[1] * whole.shape[2] * (BANDS + 1)
    assert reader.decoded_bytes() <= stats.bytes
    assert_read_equals(
        reader.read(Window(0, 0, *whole.shape[:0:-1])),
        whole,
        Window(0, 0, whole.shape[2], whole.shape[1]),
    )
    assert (cache.stats().misses, cache.stats().hits) == (rows * cols, rows * cols)
    reader.preload()  # blocks held stay: nothing read again
    assert cache.stats().misses == rows * cols


def test_budget_of_two_blocks_evicts_one_when_a_third_block_is_read(tiled):
    path, whole = tiled
    cache = BlockCache(sum(held_bytes(whole, 0, c) for c in (0, 1, 2)) - 1)
    reader = RasterReader(path, cache)
    for col in (0, 1, 2):  # blocks (0, 0), (0, 1), (0, 2)
        reader.read(Window(col * BLOCK + 3, 3, 10, 10))
    stats = cache.stats()
    assert (stats.misses, stats.hits, stats.evictions, stats.entries) == (3, 0, 1, 2)
    reader.read(Window(3, 3, 10, 10))  # block (0, 0) was the least recently used
    assert (cache.stats().misses, cache.stats().hits) == (4, 0)
    assert_read_equals(reader.read(Window(130, 0, 10, 10)), whole, Window(130, 0, 10, 10))
    assert (cache.stats().misses, cache.stats().hits) == (4, 1)


def test_cache_never_holds_more_than_its_budget_over_thousands_of_random_reads(tiled):
    path, whole = tiled
    cache = BlockCache(int(2.5 * FULL_BLOCK_BYTES))
    reader = RasterReader(path, cache)
    rng = np.random.default_rng(11)
    requests = 0
    for _ in range(3000):
        window = random_window(rng, *whole.shape[1:])
        requests += blocks_touched(window, *whole.shape[1:])
        got = reader.read(window)
        assert cache.stats().bytes <= cache.max_bytes
        assert_read_equals(got, whole, window)
    stats = cache.stats()
    assert stats.hits + stats.misses == requests
    assert stats.evictions > 0


def test_concurrent_reads_from_eight_threads_are_correct_and_counted(tiled):
    path, whole = tiled
    cache = BlockCache(10 * FULL_BLOCK_BYTES)
    reader = RasterReader(path, cache)
    requests = [0] * 8
    errors: list[BaseException] = []
    start = threading.Barrier(8)

    def work(k: int) -> None:
        rng = np.random.default_rng(100 + k)
        start.wait()
        try:
            for _ in range(150):
                window = random_window(rng, *whole.shape[1:])
                requests[k] += blocks_touched(window, *whole.shape[1:])
                assert_read_equals(reader.read(window), whole, window)
                assert cache.stats().bytes <= cache.max_bytes
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[0]
    stats = cache.stats()
    assert stats.hits + stats.misses == sum(requests)
    assert stats.bytes <= stats.max_bytes and stats.evictions > 0


def test_block_larger_than_the_budget_is_returned_but_not_kept(tiled):
    path, whole = tiled
    cache = BlockCache(held_bytes(whole, 0, 0) - 1)
    reader = RasterReader(path, cache)
    window = Window(5, 5, 30, 30)
    for _ in range(2):
        assert_read_equals(reader.read(window), whole, window)
    stats = cache.stats()
    assert (stats.entries, stats.bytes, stats.misses, stats.hits) == (0, 0, 2, 0)


def test_reader_reopens_after_close(tiled):
    path, whole = tiled
    reader = RasterReader(path, BlockCache(0))
    reader.read(Window(0, 0, 10, 10))
    reader.close()
    assert_read_equals(reader.read(Window(200, 200, 90, 90)), whole, Window(200, 200, 90, 90))


def test_read_values_apply_the_files_scale_and_offset(tmp_path):
    rng = np.random.default_rng(4)
    stored = rng.integers(-1000, 1000, (2, 100, 130), dtype=np.int16)
    path = tmp_path / "scaled.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=130,
        height=100,
        count=2,
        dtype="int16",
        nodata=-32768,
        tiled=True,
        blockxsize=64,
        blockysize=64,
    ) as out:
        out.write(stored)
        out.scales = (0.5, 0.01)
        out.offsets = (10.0, -3.0)
    values = RasterReader(path, BlockCache(1 << 24)).read_values(Window(-2, 30, 80, 40))
    assert values.dtype == np.float32
    assert np.ma.getmaskarray(values)[:, :, :2].all()
    np.testing.assert_allclose(values[0, :, 2:], stored[0, 30:70, :78] * 0.5 + 10.0, rtol=1e-6)
    np.testing.assert_allclose(values[1, :, 2:], stored[1, 30:70, :78] * 0.01 - 3.0, atol=1e-5)


# The cache on its own, with arrays of known size.


def loader(nbytes: int, calls: list[str], key: str):
    def load() -> np.ndarray:
        calls.append(key)
        return np.zeros(nbytes, np.uint8)

    return load


def test_reading_a_b_a_is_two_misses_and_one_hit():
    cache, calls = BlockCache(10_000), []
    for key in "ABA":
        cache.get(key, loader(1000, calls, key))
    stats = cache.stats()
    assert (stats.misses, stats.hits, stats.evictions, stats.bytes) == (2, 1, 0, 2000)
    assert calls == ["A", "B"]


def test_budget_of_two_blocks_evicts_the_least_recently_used():
    cache, calls = BlockCache(2000), []
    for key in "ABC":
        cache.get(key, loader(1000, calls, key))
    assert (cache.stats().evictions, cache.stats().entries) == (1, 2)
    cache, calls = BlockCache(2000), []
    for key in "ABACAB":
        cache.get(key, loader(1000, calls, key))
    # C evicts B (A was used more recently); B then evicts C
    assert calls == ["A", "B", "C", "B"]
    stats = cache.stats()
    assert (stats.hits, stats.misses, stats.evictions, stats.bytes) == (2, 4, 2, 2000)


def test_masked_values_count_their_mask_against_the_budget():
    value = np.ma.MaskedArray(np.zeros((3, 10, 10), np.float32), mask=np.zeros((3, 10, 10), bool))
    assert array_nbytes(value) == 3 * 10 * 10 * (4 + 1)
    assert array_nbytes(np.ma.MaskedArray(np.zeros(8, np.int16))) == 16
    cache = BlockCache(10_000)
    cache.get("k", lambda: value)
    assert cache.stats().bytes == 1500


def test_cached_values_are_read_only():
    cache = BlockCache(10_000)
    plain = cache.get("plain", lambda: np.ones(4))
    with pytest.raises(ValueError, match="read-only"):
        plain[0] = 5
    masked = cache.get("masked", lambda: np.ma.MaskedArray(np.ones(4), mask=[0, 1, 0, 0]))
    with pytest.raises(ValueError, match="read-only"):
        masked[0] = 5
    with pytest.raises(ValueError, match="read-only"):
        np.ma.getmaskarray(masked)[0] = True


def test_shared_blocks_cannot_be_modified_by_a_caller(tiled):
    path, whole = tiled
    reader = RasterReader(path, BlockCache(1 << 24))
    block = reader.block(0, 0)
    with pytest.raises(ValueError, match="read-only"):
        block[0, 0, 0] = 1
    assert_read_equals(reader.read(Window(0, 0, BLOCK, BLOCK)), whole, Window(0, 0, BLOCK, BLOCK))


def test_value_larger_than_the_budget_is_returned_and_not_kept():
    cache, calls = BlockCache(999), []
    for _ in range(2):
        assert cache.get("big", loader(1000, calls, "big")).nbytes == 1000
    stats = cache.stats()
    assert (stats.entries, stats.bytes, stats.misses, stats.evictions) == (0, 0, 2, 0)
    assert calls == ["big", "big"]


def test_concurrent_misses_of_one_key_decode_once():
    cache, calls = BlockCache(10_000), []
    start = threading.Barrier(8)
    results: list[np.ndarray] = []

    def slow() -> np.ndarray:
        calls.append("k")
        time.sleep(0.1)
        return np.arange(10)

    def work() -> None:
        start.wait()
        results.append(cache.get("k", slow))

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == ["k"]
    assert all(r is results[0] for r in results) and len(results) == 8
    assert (cache.stats().misses, cache.stats().hits) == (1, 7)


def test_failed_load_is_not_cached_and_the_next_get_loads_again():
    cache = BlockCache(10_000)

    def broken() -> np.ndarray:
        raise OSError("decode failed")

    with pytest.raises(OSError, match="decode failed"):
        cache.get("k", broken)
    np.testing.assert_array_equal(cache.get("k", lambda: np.arange(3)), [0, 1, 2])
    assert (cache.stats().misses, cache.stats().entries) == (2, 1)


def test_clear_drops_entries_but_keeps_counters():
    cache, calls = BlockCache(10_000), []
    cache.get("A", loader(100, calls, "A"))
    cache.get("A", loader(100, calls, "A"))
    cache.clear()
    stats = cache.stats()
    assert (stats.entries, stats.bytes, stats.hits, stats.misses) == (0, 0, 1, 1)
    cache.get("A", loader(100, calls, "A"))
    assert calls == ["A", "A"]


def test_negative_budget_is_rejected():
    with pytest.raises(ValueError, match="budget"):
        BlockCache(-1)


def test_a_mask_every_band_shares_is_held_once(tiled):
    """Blocks whose bands are all masked alike (the no-data patch, or no zeros at all) keep
    one mask band, broadcast; blocks where the bands' zeros differ keep all; reads are the
    same either way."""
    path, whole = tiled
    masks = np.ma.getmaskarray(whole)
    blocks = [
        (r, c) for r in range(masks.shape[1] // BLOCK) for c in range(masks.shape[2] // BLOCK)
    ]
    shared = [held_bytes(whole, r, c) < FULL_BLOCK_BYTES for r, c in blocks]
    assert any(shared) and not all(shared)  # the raster has both kinds
    reader = RasterReader(path, BlockCache(1 << 26))
    for (r, c), is_shared in zip(blocks, shared, strict=True):
        block = reader.block(r, c)
        assert array_nbytes(block) == held_bytes(whole, r, c)
        assert (np.ma.getmask(block).strides[0] == 0) == is_shared
        window = Window(c * BLOCK, r * BLOCK, BLOCK, BLOCK)
        assert_read_equals(reader.read(window), whole, window)
