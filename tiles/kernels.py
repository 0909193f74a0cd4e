"""Compiled kernels of tile rendering (numba, GIL released): a nearest-neighbour warp driven
by a grid of control points, and the rows of an RGBA PNG.

Threads rendering tiles run in parallel only while none holds the GIL. The numpy and OpenCV
steps these kernels replace each released it for tens of microseconds, and taking it back
after each meant queueing behind the other threads (on 2 cores, two renders at once reached
1.2× one). Each kernel is one call that holds it for none of its work.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(nogil=True, cache=True)
def warp_nearest(
    values: np.ndarray,
    missing: np.ndarray,
    cols: np.ndarray,
    rows: np.ndarray,
    size: int,
) -> tuple[np.ndarray, np.ndarray]:
    """`values` (bands, h, w) sampled onto a `size`-px square tile.

    `cols`, `rows` (c, c) float64: the source position (fractional pixel index, pixel (r, k)
    covering [k, k + 1) × [r, r + 1)) of c × c evenly spaced tile pixel centres, the first and
    the last included; in between, positions are interpolated linearly along each axis (as
    GDAL's approximate transformer does). Each tile pixel takes the source pixel containing
    its position. Returns (data (bands, size, size), values' dtype, 0 where no data;
    mask (size, size) bool, True where the position falls outside `values` or on a pixel
    whose `missing` (bands, h, w) is True in any band).
    """
    bands, height, width = values.shape
    c = cols.shape[0]
    data = np.zeros((bands, size, size), values.dtype)
    mask = np.ones((size, size), np.bool_)
    step = (c - 1) / (size - 1)
    # per tile row and column: the control interval and the weight of its far end
    k_of = np.empty(size, np.int64)
    w_of = np.empty(size, np.float64)
    for i in range(size):
        pos = i * step
        k = min(int(pos), c - 2)
        k_of[i] = k
        w_of[i] = pos - k
    # bilinear is separable: first along the rows of control points, then along the tile row
    row_c = np.empty(c, np.float64)
    row_r = np.empty(c, np.float64)
    for i in range(size):
        ki, wi = k_of[i], w_of[i]
        for k in range(c):
            row_c[k] = cols[ki, k] * (1 - wi) + cols[ki + 1, k] * wi
            row_r[k] = rows[ki, k] * (1 - wi) + rows[ki + 1, k] * wi
        for j in range(size):
            kj, wj = k_of[j], w_of[j]
            x = row_c[kj] * (1 - wj) + row_c[kj + 1] * wj
            y = row_r[kj] * (1 - wj) + row_r[kj + 1] * wj
            # NaN positions fail both comparisons and stay masked
            if not (x >= 0 and x < width and y >= 0 and y < height):
                continue
            sx, sy = int(x), int(y)
            ok = True
            for b in range(bands):
                if missing[b, sy, sx]:
                    ok = False
                    break
            if ok:
                mask[i, j] = False
                for b in range(bands):
                    data[b, i, j] = values[b, sy, sx]
    return data, mask


@njit(nogil=True, cache=True)
def png_rgba_rows(pixels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The filtered scanlines of an 8-bit RGBA PNG: (rows, 1 + 4·cols) uint8, each row its
    filter type (1, SUB: each byte minus the byte one pixel to its left, modulo 256) and its
    bytes. `pixels` (1 or 3, rows, cols) uint8 (one band is grey); RGBA is (0, 0, 0, 0) where
    `mask` (rows, cols) is True, else the colour with alpha 255."""
    bands, n_rows, n_cols = pixels.shape
    green, blue = min(1, bands - 1), min(2, bands - 1)
    raw = np.empty((n_rows, 1 + 4 * n_cols), np.uint8)
    for i in range(n_rows):
        raw[i, 0] = 1
        r0 = g0 = b0 = a0 = np.uint8(0)
        for j in range(n_cols):
            if mask[i, j]:
                r = g = b = a = np.uint8(0)
            else:
                r, g, b = pixels[0, i, j], pixels[green, i, j], pixels[blue, i, j]
                a = np.uint8(255)
            o = 1 + 4 * j
            raw[i, o] = r - r0
            raw[i, o + 1] = g - g0
            raw[i, o + 2] = b - b0
            raw[i, o + 3] = a - a0
            r0, g0, b0, a0 = r, g, b, a
    return raw


def load_kernels() -> None:
    """Load the compiled kernels now rather than at the first tile: the first compiled call in
    a process imports numba's registries and reads its cache (~0.3 s, holding the GIL)."""
    pixels = np.zeros((3, 1, 1), np.uint8)
    missing = np.zeros((3, 1, 1), np.bool_)
    control = np.zeros((2, 2))
    for values in (pixels, pixels.astype(np.float32)):
        warp_nearest(values, missing, control, control, 2)
    png_rgba_rows(pixels, missing[0])
