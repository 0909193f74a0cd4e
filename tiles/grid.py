"""The scene grid: CRS, affine transform and shape, with conversions between frames.

Frames:
- world: x (easting), y (northing) in metres in the grid's projected CRS;
- raster: (row, col) indices from the upper-left corner, row growing southward.
A pixel (row, col) covers world [x0 + col*res, x0 + (col+1)*res) in x; its centre is at
col + 0.5, row + 0.5 in raster coordinates.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from affine import Affine
from pyproj import Transformer
from rasterio.crs import CRS
from rasterio.windows import Window

from tiles.errors import InvalidInput

# pixels: snapping tolerance, above the float64 rounding of coordinates of ~1e7 m
SNAP_EPS = 1e-6


@dataclass(frozen=True)
class GridSpec:
    """A north-up raster grid: `crs` (projected, metres), `transform` (pixel → world), shape."""

    crs: CRS
    transform: Affine
    width: int
    height: int

    def __hash__(self) -> int:
        # a CRS object hashes its WKT, exported anew each time (~10 µs); the remembered
        # WKT's string hash is computed once, and grids key the caches of every tile
        return hash((crs_text(self.crs), self.transform, self.width, self.height))

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise InvalidInput(f"grid has zero size ({self.width}×{self.height} px)")
        if self.transform.b != 0 or self.transform.d != 0 or self.transform.e >= 0:
            raise InvalidInput("grid must be north-up (no rotation, negative y pixel size)")

    @classmethod
    def from_bounds(
        cls, crs: CRS, left: float, bottom: float, right: float, top: float, resolution: float
    ) -> GridSpec:
        """The grid of square `resolution`-metre pixels covering the bounds, snapped outward."""
        if not resolution > 0:
            raise InvalidInput(f"resolution must be > 0 m, got {resolution}")
        # snap in lattice indices with a tolerance above float64 rounding of large coordinates
        i0 = math.floor(left / resolution + SNAP_EPS)
        i1 = math.ceil(right / resolution - SNAP_EPS)
        j0 = math.floor(bottom / resolution + SNAP_EPS)
        j1 = math.ceil(top / resolution - SNAP_EPS)
        x0, y0, width, height = i0 * resolution, j1 * resolution, i1 - i0, j1 - j0
        return cls(crs, Affine(resolution, 0.0, x0, 0.0, -resolution, y0), width, height)

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, cols)."""
        return self.height, self.width

    @property
    def resolution(self) -> float:
        """Pixel size in metres (square pixels)."""
        return self.transform.a

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(left, bottom, right, top) in metres, scene CRS."""
        left, top = self.transform.c, self.transform.f
        return (
            left,
            top + self.height * self.transform.e,
            left + self.width * self.transform.a,
            top,
        )

    def xy_to_rowcol(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of pixels containing world points x, y (metres); may be outside."""
        with np.errstate(over="ignore", invalid="ignore"):
            cols = np.floor((np.asarray(x, np.float64) - self.transform.c) / self.transform.a)
            rows = np.floor((np.asarray(y, np.float64) - self.transform.f) / self.transform.e)
        # far-away or non-finite points land far outside the grid, without int64 overflow
        big = float(2**62)
        rows = np.clip(np.nan_to_num(rows, nan=-big, posinf=big, neginf=-big), -big, big)
        cols = np.clip(np.nan_to_num(cols, nan=-big, posinf=big, neginf=-big), -big, big)
        return rows.astype(np.int64), cols.astype(np.int64)

    def rowcol_to_xy(self, rows: np.ndarray, cols: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World x, y (metres) of the centres of pixels (row, col)."""
        x = self.transform.c + (np.asarray(cols, dtype=np.float64) + 0.5) * self.transform.a
        y = self.transform.f + (np.asarray(rows, dtype=np.float64) + 0.5) * self.transform.e
        return x, y

    def contains(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Boolean mask of (row, col) indices inside the grid."""
        rows, cols = np.asarray(rows), np.asarray(cols)
        return (rows >= 0) & (rows < self.height) & (cols >= 0) & (cols < self.width)

    def window_for_bounds(self, left: float, bottom: float, right: float, top: float) -> Window:
        """The pixel window (may extend outside the grid) covering world bounds, snapped outward."""
        col0 = math.floor((left - self.transform.c) / self.transform.a + SNAP_EPS)
        col1 = math.ceil((right - self.transform.c) / self.transform.a - SNAP_EPS)
        row0 = math.floor((top - self.transform.f) / self.transform.e + SNAP_EPS)
        row1 = math.ceil((bottom - self.transform.f) / self.transform.e - SNAP_EPS)
        return Window(col0, row0, max(col1 - col0, 0), max(row1 - row0, 0))

    def window_transform(self, window: Window) -> Affine:
        """The pixel → world transform of a window of this grid."""
        return self.transform @ Affine.translation(window.col_off, window.row_off)

    def window_grid(self, window: Window) -> GridSpec:
        """A window of this grid as a grid of its own."""
        return GridSpec(
            self.crs, self.window_transform(window), int(window.width), int(window.height)
        )

    def coarsened(self, factor: int) -> GridSpec:
        """The grid of factor×factor blocks of this grid's pixels from its origin (sizes
        rounded up: the last block may reach past the edge)."""
        return GridSpec(
            self.crs,
            self.transform @ Affine.scale(factor),
            -(-self.width // factor),
            -(-self.height // factor),
        )

    def blocks(self, size: int, halo: int = 0) -> Iterator[tuple[Window, Window]]:
        """Tile the grid into `size`-px blocks: yields (core window, core window grown by `halo`).

        Core windows are clipped to the grid; halo windows may extend outside it.
        """
        for row in range(0, self.height, size):
            for col in range(0, self.width, size):
                core = Window(col, row, min(size, self.width - col), min(size, self.height - row))
                yield (
                    core,
                    Window(col - halo, row - halo, core.width + 2 * halo, core.height + 2 * halo),
                )

    def to_dict(self) -> dict:
        """JSON-serialisable form (CRS as WKT, transform as 6 GDAL-order coefficients)."""
        return {
            "crs": self.crs.to_wkt(),
            "transform": list(self.transform.to_gdal()),
            "width": self.width,
            "height": self.height,
        }

    @classmethod
    def from_dict(cls, d: dict) -> GridSpec:
        """Inverse of `to_dict`."""
        return cls(
            CRS.from_user_input(d["crs"]),
            Affine.from_gdal(*d["transform"]),
            int(d["width"]),
            int(d["height"]),
        )


def require_metric_crs(crs: CRS) -> CRS:
    """`crs` if it is projected with metre units; else InvalidInput saying what is accepted."""
    if not crs.is_projected:
        raise InvalidInput(f"scene CRS must be projected (metres), got {crs.to_string()}")
    units = (crs.linear_units or "").lower()
    if units not in ("metre", "meter", "m", "metres", "meters"):
        raise InvalidInput(f"scene CRS must have metre units, got '{units}' ({crs.to_string()})")
    return crs


@lru_cache(maxsize=64)
def _transformer(src: str, dst: str) -> Transformer:
    return Transformer.from_crs(src, dst, always_xy=True)


_WKT: dict[int, tuple[CRS, str]] = {}


def crs_text(crs: CRS | str) -> str:
    """The WKT of a CRS object, remembered per object (CRS objects are immutable, and a
    scene's is exported for every batch, patch and tile: ~23 µs each time), or a string."""
    if not isinstance(crs, CRS):
        return str(crs)
    known = _WKT.get(id(crs))
    if known is not None and known[0] is crs:
        return known[1]
    if len(_WKT) >= 256:
        _WKT.clear()
    text = _WKT[id(crs)] = (crs, crs.to_wkt())
    return text[1]


def transform_xy(
    x: np.ndarray, y: np.ndarray, src: CRS | str, dst: CRS | str
) -> tuple[np.ndarray, np.ndarray]:
    """Points (x, y) in `src` → (x, y) in `dst` (pyproj, x = easting/longitude first).

    The one CRS conversion of the project; raises InvalidInput for an unknown CRS.
    """
    src_s, dst_s = crs_text(src), crs_text(dst)
    if src_s == dst_s:
        return np.asarray(x, np.float64), np.asarray(y, np.float64)
    try:
        transformer = _transformer(src_s, dst_s)
    except Exception as exc:  # pyproj raises CRSError and ProjError subclasses
        raise InvalidInput(f"cannot convert coordinates from {src!s:.60}: {exc}") from None
    tx, ty = transformer.transform(np.asarray(x, np.float64), np.asarray(y, np.float64))
    return np.asarray(tx), np.asarray(ty)
