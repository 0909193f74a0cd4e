"""Tile encoders: PNG (RGBA and palette), float16 NPY and GeoTIFF, mostly off the GIL.

The bulk of each encoder runs in code that releases the GIL, so threads encoding tiles run
in parallel: a compiled kernel (`tiles.kernels.png_rgba_rows`) for RGBA rows, ISA-L's
deflate (`isal_zlib`, ~4× zlib's speed at level 1, and it releases the GIL) for every PNG,
zlib's checksum, numpy casts for NPY, GDAL for GeoTIFF. Masks are (rows, cols) bool, True
where there is no data.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from affine import Affine
from isal import isal_zlib
from rasterio.crs import CRS
from rasterio.io import MemoryFile

from tiles import colormaps
from tiles.kernels import png_rgba_rows

# ISA-L deflate level of tile PNGs (0–3): 1 is its fastest with the smaller output
PNG_LEVEL = 1
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def encode_png_rgba(rgb: np.ndarray, mask: np.ndarray) -> bytes:
    """RGBA PNG of uint8 `rgb` (3, rows, cols) or grey (1, rows, cols); alpha 0 (and colour
    0) where `mask` is True, else 255. Rows use PNG's SUB filter (each byte minus the one a
    pixel to its left), which deflates photographs well at a fraction of adaptive filtering."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[0] not in (1, 3):
        raise ValueError(f"PNG needs uint8 (1 or 3, rows, cols), got {rgb.dtype} {rgb.shape}")
    _, rows, cols = rgb.shape
    raw = png_rgba_rows(rgb, np.asarray(mask, bool))
    return _png(struct.pack(">IIBBBBB", cols, rows, 8, 6, 0, 0, 0), raw)


def _chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(payload, zlib.crc32(kind))
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def _png(header: bytes, raw: np.ndarray, *chunks: tuple[bytes, bytes]) -> bytes:
    """A PNG of an IHDR `header`, filtered rows `raw` (rows, 1 + row bytes) and any chunks
    that go before the image data (PLTE, tRNS)."""
    return b"".join(
        [
            PNG_SIGNATURE,
            _chunk(b"IHDR", header),
            *(_chunk(kind, payload) for kind, payload in chunks),
            _chunk(b"IDAT", isal_zlib.compress(raw.data, PNG_LEVEL)),
            _chunk(b"IEND", b""),
        ]
    )


def encode_png_palette(indices: np.ndarray, palette: np.ndarray) -> bytes:
    """8-bit palette PNG of uint8 `indices` (rows, cols) into a (256, 4) RGBA `palette`
    (alpha as the tRNS chunk). Rows are unfiltered, as PNG advises for palette images."""
    if indices.dtype != np.uint8 or indices.ndim != 2:
        raise ValueError(f"palette PNG needs uint8 (rows, cols), got {indices.dtype}")
    rows, cols = indices.shape
    raw = np.zeros((rows, cols + 1), np.uint8)  # each row: filter type 0, then its indices
    raw[:, 1:] = indices
    return _png(
        struct.pack(">IIBBBBB", cols, rows, 8, 3, 0, 0, 0),
        raw,
        (b"PLTE", np.ascontiguousarray(palette[:, :3]).tobytes()),
        (b"tRNS", np.ascontiguousarray(palette[:, 3]).tobytes()),
    )


def encode_png_colormap(values: np.ndarray, mask: np.ndarray, colormap: str) -> bytes:
    """Palette PNG of float `values` (rows, cols) through the colour map named `colormap`
    (tiles.colormaps); transparent where `mask` is True or the value is NaN."""
    cm = colormaps.colormap(colormap)
    return encode_png_palette(cm.index(values, mask), cm.lut)


def encode_npy(data: np.ndarray, mask: np.ndarray) -> bytes:
    """An .npy file (numpy's `np.save` format, loads with `np.load`) of `data`
    (bands, rows, cols) as float16 in C order, NaN where `mask` (rows, cols) is True.

    float16 keeps about 3 significant digits and |values| ≤ 65504: larger finite values
    saturate at ±65504 (a lethal cost, 65535, reads back as 65504), never inf.
    """
    if data.ndim != 3 or data.shape[1:] != mask.shape:
        raise ValueError(
            f"NPY needs (bands, rows, cols) data and a (rows, cols) mask, got "
            f"{data.shape} and {mask.shape}"
        )
    limit = float(np.finfo(np.float16).max)
    half = np.where(mask, np.float16(np.nan), np.clip(data, -limit, limit).astype(np.float16))
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(half), allow_pickle=False)
    return buf.getvalue()


def encode_geotiff(
    data: np.ndarray,
    mask: np.ndarray,
    crs: CRS,
    transform: Affine,
    band_names: Sequence[str],
) -> bytes:
    """An uncompressed float32 GeoTIFF of `data` (bands, rows, cols) georeferenced by `crs`
    and `transform` (pixel → CRS), nodata NaN where `mask` is True, band descriptions
    `band_names`."""
    bands, rows, cols = data.shape
    if len(band_names) != bands or mask.shape != (rows, cols):
        raise ValueError(f"GeoTIFF needs {bands} band names and a {rows}×{cols} mask")
    values = np.where(mask, np.float32(np.nan), data.astype(np.float32))
    with MemoryFile() as mem:
        with mem.open(
            driver="GTiff",
            width=cols,
            height=rows,
            count=bands,
            dtype="float32",
            crs=crs,
            transform=transform,
            nodata=np.nan,
        ) as ds:
            ds.write(values)
            for band, name in enumerate(band_names, start=1):
                ds.set_band_description(band, name)
        return mem.read()


@lru_cache(maxsize=8)
def transparent_png(size: int = 256) -> bytes:
    """A fully transparent `size`×`size` PNG (for tiles without data)."""
    return encode_png_palette(
        np.full((size, size), colormaps.NODATA_INDEX, np.uint8), np.zeros((256, 4), np.uint8)
    )
