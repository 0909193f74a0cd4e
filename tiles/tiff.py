"""The TIFF pieces a COG is made of: tag sets, image file directories, and tile codecs.

`CogWriter` (tiles/cog.py) assembles files from these. Tags that describe the raster
(georeferencing, nodata, band descriptions and scales, sample format, photometric, predictor,
compression) are taken verbatim from a one-pixel template GDAL writes with the same settings,
so they are exactly what GDAL itself would write; only the layout tags (sizes, tile offsets
and byte counts) are ours. Little-endian, classic TIFF or BigTIFF.
"""

from __future__ import annotations

import struct
import threading
import zlib
from dataclasses import dataclass

import numpy as np
import zstandard

# Tag numbers (TIFF 6.0, GeoTIFF 1.1, GDAL private tags).
NEW_SUBFILE_TYPE = 254
IMAGE_WIDTH, IMAGE_LENGTH = 256, 257
BITS_PER_SAMPLE = 258
COMPRESSION = 259
STRIP_TAGS = (273, 278, 279)
SAMPLES_PER_PIXEL = 277
PLANAR_CONFIG = 284
PREDICTOR = 317
TILE_WIDTH, TILE_LENGTH, TILE_OFFSETS, TILE_BYTE_COUNTS = 322, 323, 324, 325
SAMPLE_FORMAT = 339
GEO_TAGS = (33550, 33922, 34264, 34735, 34736, 34737)
GDAL_METADATA = 42112

SUBFILE_REDUCED, SUBFILE_MASK = 1, 4
SHORT, LONG, LONG8 = 3, 4, 16
TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8, 16: 8}
NO_COMPRESSION, DEFLATE, ZSTD = 1, 8, 50000
# ZSTD level 1 (fast strategy, 512 KiB window, 7-byte minimum match) with a match table of
# 2¹² entries instead of level 1's 2¹⁴: tiles of noisy rasters are mostly literals, and the
# smaller table stays in L1. Measured on 512-px tiles: feature stack 11.4 → 9.8 ms, ratio
# 0.354 → 0.352; RGB imagery 3.3 → 2.3 ms, ratio 0.364 → 0.372. Any ZSTD decoder reads it.
ZSTD_PARAMETERS = zstandard.ZstdCompressionParameters(
    window_log=19,
    hash_log=12,
    chain_log=13,
    search_log=1,
    min_match=7,
    strategy=zstandard.STRATEGY_FAST,
)


@dataclass(frozen=True)
class Tag:
    """One TIFF tag value: field type, count, and the little-endian value bytes."""

    type: int
    count: int
    raw: bytes

    @classmethod
    def of(cls, type_: int, values: list[int] | np.ndarray) -> Tag:
        fmt = {SHORT: "<u2", LONG: "<u4", LONG8: "<u8"}[type_]
        arr = np.asarray(values, dtype=fmt)
        return cls(type_, arr.size, arr.tobytes())


Tags = dict[int, Tag]


def read_ifds(data: bytes) -> list[Tags]:
    """All image file directories of a little-endian classic TIFF held in `data`."""
    if data[:4] != b"II*\x00":
        raise ValueError("not a little-endian classic TIFF")
    ifds, offset = [], struct.unpack_from("<I", data, 4)[0]
    while offset:
        (n,) = struct.unpack_from("<H", data, offset)
        tags: Tags = {}
        for i in range(n):
            code, type_, count, value = struct.unpack_from("<HHII", data, offset + 2 + 12 * i)
            size = TYPE_SIZES[type_] * count
            start = offset + 2 + 12 * i + 8 if size <= 4 else value
            tags[code] = Tag(type_, count, bytes(data[start : start + size]))
        ifds.append(tags)
        (offset,) = struct.unpack_from("<I", data, offset + 2 + 12 * n)
    return ifds


def tag_value(tags: Tags, code: int, default: int = 0) -> int:
    """First value of an integer tag."""
    tag = tags.get(code)
    if tag is None:
        return default
    fmt = {1: "<B", 3: "<H", 4: "<I", 16: "<Q"}[tag.type]
    return struct.unpack_from(fmt, tag.raw)[0]


def ifd_size(tags: Tags, big: bool) -> int:
    """Bytes the directory of `tags` takes, its out-of-line values included."""
    entry, head, inline = (20, 8 + 8, 8) if big else (12, 2 + 4, 4)
    size = head + entry * len(tags)
    for tag in tags.values():
        if len(tag.raw) > inline:
            size += len(tag.raw) + (len(tag.raw) & 1)
    return size


def ifd_bytes(tags: Tags, offset: int, next_offset: int, big: bool) -> bytes:
    """The directory of `tags` placed at file `offset`, out-of-line values right after it."""
    if big:
        entry_fmt, count_fmt, next_fmt, inline = "<HHQ", "<Q", "<Q", 8
    else:
        entry_fmt, count_fmt, next_fmt, inline = "<HHI", "<H", "<I", 4
    codes = sorted(tags)
    head = struct.pack(count_fmt, len(codes))
    extra_at = offset + len(head) + (20 if big else 12) * len(codes) + (8 if big else 4)
    entries, extra = bytearray(), bytearray()
    for code in codes:
        tag = tags[code]
        entries += struct.pack(entry_fmt, code, tag.type, tag.count)
        if len(tag.raw) <= inline:
            entries += tag.raw.ljust(inline, b"\x00")
        else:
            entries += struct.pack("<Q" if big else "<I", extra_at + len(extra))
            extra += tag.raw + b"\x00" * (len(tag.raw) & 1)
    out = head + bytes(entries) + struct.pack(next_fmt, next_offset) + bytes(extra)
    assert len(out) == ifd_size(tags, big)
    return out


def header_bytes(first_ifd: int, big: bool) -> bytes:
    """The file header pointing at the first directory."""
    if big:
        return b"II+\x00" + struct.pack("<HHQ", 8, 0, first_ifd)
    return b"II*\x00" + struct.pack("<I", first_ifd)


_local = threading.local()


def _zstd(data: bytes | memoryview) -> bytes:
    compressor = getattr(_local, "zstd", None)
    if compressor is None:  # compressors are not shareable between threads
        compressor = _local.zstd = zstandard.ZstdCompressor(compression_params=ZSTD_PARAMETERS)
    return compressor.compress(data)


class TileCodec:
    """Encodes one tile as its directory's tags say (predictor, then compression).

    Tiles are (rows, cols, samples) arrays of the directory's sample type (pixel-interleaved)
    or, for 1-bit masks, (rows, cols) booleans.
    """

    def __init__(self, tags: Tags) -> None:
        self.compression = tag_value(tags, COMPRESSION, NO_COMPRESSION)
        self.predictor = tag_value(tags, PREDICTOR, 1)
        self.bits = tag_value(tags, BITS_PER_SAMPLE, 8)
        if self.compression not in (NO_COMPRESSION, DEFLATE, ZSTD):
            raise ValueError(f"TIFF compression {self.compression} is not supported")
        if self.predictor not in (1, 2, 3):
            raise ValueError(f"TIFF predictor {self.predictor} is not supported")

    def encode(self, tile: np.ndarray) -> bytes:
        if self.bits == 1:
            data = np.packbits(tile.astype(bool), axis=1)  # rows padded to bytes, MSB first
        elif self.predictor == 2:
            data = _horizontal_difference(tile)
        elif self.predictor == 3:
            data = _floating_point_difference(tile)
        else:
            data = tile
        raw = np.ascontiguousarray(data).data
        if self.compression == ZSTD:
            return _zstd(raw)
        if self.compression == DEFLATE:
            return zlib.compress(raw, 6)
        return bytes(raw)


def _horizontal_difference(tile: np.ndarray) -> np.ndarray:
    """TIFF predictor 2: each sample minus the same sample of the pixel to its left (wrapping)."""
    unsigned = tile.view(f"<u{tile.dtype.itemsize}")
    out = np.empty_like(unsigned)
    out[:, 0] = unsigned[:, 0]
    np.subtract(unsigned[:, 1:], unsigned[:, :-1], out=out[:, 1:])
    return out


def _floating_point_difference(tile: np.ndarray) -> np.ndarray:
    """TIFF predictor 3: each row's sample bytes split into planes, most significant first,
    then each byte minus the byte one sample to its left (wrapping)."""
    rows, cols, samples = tile.shape
    width = tile.dtype.itemsize
    planes = (
        np.ascontiguousarray(tile, dtype=f"<f{width}")
        .view(np.uint8)
        .reshape(rows, cols * samples, width)[:, :, ::-1]
        .transpose(0, 2, 1)
        .reshape(rows, width * cols * samples)
    )
    out = np.empty_like(planes)
    out[:, :samples] = planes[:, :samples]
    np.subtract(planes[:, samples:], planes[:, :-samples], out=out[:, samples:])
    return out
