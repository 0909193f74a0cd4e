"""Colour maps for tiles and their legends, without matplotlib.

A colour map turns one value per pixel into one of 255 colours: `colormap_index` scales
values linearly from the map's `low` (index 0) to `high` (index 254), clipping outside; index
255 (`NODATA_INDEX`) is no data and transparent. `colormap_lut` is the (256, 4) RGBA table.

Maps:
- ``cost``: ln cost (mollsvc.costs: y = ln cost, cost in [16, 65535]) from ln 16 to ln 65535,
  so the scale is logarithmic in cost: green (road) → yellow (≈ 1 000) → red (≈ 29 000)
  → black (65 535, lethal).
- ``sigma``: the predictive standard deviation of ln cost, 0 → 3, viridis (its lightness
  increases monotonically).
- ``confidence``: 0 (not confident, orange) or 1 (confident, blue); values below 0.5 are 0.
- ``feature``: a feature in [-1, 1], greyscale black → white.
- ``rgb``: 8-bit imagery passed through (`rgb8`), no colour table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import cv2
import numpy as np

from tiles.errors import TilesError

NODATA_INDEX = 255
LEVELS = 255  # indices 0…254 carry values
RGB = "rgb"

Rgb = tuple[int, int, int]


class UnknownColormap(TilesError):
    """A colour map name that does not exist (or has no colour table)."""


@dataclass(frozen=True)
class Colormap:
    """A linear map of values in [low, high] onto colours interpolated between `stops`
    (fraction in [0, 1], RGB); `ticks` are (value, label) pairs for the legend."""

    name: str
    title: str
    low: float
    high: float
    stops: tuple[tuple[float, Rgb], ...]
    ticks: tuple[tuple[float, str], ...]

    def index(self, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """uint8 indices (same shape as `values`): 0…254 for values low…high (clipped),
        NODATA_INDEX where `mask` is True or the value is NaN."""
        values = np.asarray(values, np.float32)
        scaled = (values - np.float32(self.low)) * np.float32((LEVELS - 1) / (self.high - self.low))
        np.clip(scaled, 0, LEVELS - 1, out=scaled)
        scaled += np.float32(0.5)
        nodata = np.isnan(values) if mask is None else np.isnan(values) | mask
        scaled[nodata] = NODATA_INDEX
        return scaled.astype(np.uint8)

    @cached_property
    def lut(self) -> np.ndarray:
        """(256, 4) uint8 RGBA: entries 0…254 the ramp, entry 255 transparent."""
        fractions = np.linspace(0.0, 1.0, LEVELS)
        positions = [p for p, _ in self.stops]
        lut = np.zeros((256, 4), np.uint8)
        for channel in range(3):
            colour = [c[channel] for _, c in self.stops]
            lut[:LEVELS, channel] = np.round(np.interp(fractions, positions, colour))
        lut[:LEVELS, 3] = 255
        lut.flags.writeable = False
        return lut


def _hex(code: str) -> Rgb:
    return int(code[1:3], 16), int(code[3:5], 16), int(code[5:7], 16)


# mollsvc.costs' range, restated because tiles/ does not import the domain (tests check both)
LN_COST_LOW, LN_COST_HIGH = math.log(16), math.log(65535)
# matplotlib's viridis sampled at 9 evenly spaced points
VIRIDIS = tuple(
    (i / 8, _hex(c))
    for i, c in enumerate(
        [
            "#440154",
            "#472c7a",
            "#3b518b",
            "#2c718e",
            "#21908d",
            "#27ad81",
            "#5cc863",
            "#aadc32",
            "#fde725",
        ]
    )
)

COLORMAPS: dict[str, Colormap] = {
    cm.name: cm
    for cm in (
        Colormap(
            "cost",
            "cost (log scale; black = lethal)",
            LN_COST_LOW,
            LN_COST_HIGH,
            ((0.0, (26, 150, 65)), (0.5, (255, 230, 0)), (0.9, (215, 25, 28)), (1.0, (0, 0, 0))),
            tuple(
                (math.log(c), label)
                for c, label in (
                    (16, "16"),
                    (100, "100"),
                    (1000, "1k"),
                    (10000, "10k"),
                    (65535, "65535"),
                )
            ),
        ),
        Colormap(
            "sigma",
            "sigma of ln cost",
            0.0,
            3.0,
            VIRIDIS,
            ((0.0, "0"), (1.0, "1"), (2.0, "2"), (3.0, "3")),
        ),
        Colormap(
            "confidence",
            "confidence",
            0.0,
            1.0,
            (
                (0.0, (240, 140, 30)),
                (0.5, (240, 140, 30)),
                (0.5 + 1e-9, (40, 110, 200)),
                (1.0, (40, 110, 200)),
            ),
            ((0.25, "not confident"), (0.75, "confident")),
        ),
        Colormap(
            "feature",
            "feature value",
            -1.0,
            1.0,
            ((0.0, (0, 0, 0)), (1.0, (255, 255, 255))),
            ((-1.0, "-1"), (0.0, "0"), (1.0, "1")),
        ),
    )
}
NAMES = (*COLORMAPS, RGB)


def colormap(name: str) -> Colormap:
    """The colour map called `name` (one with a colour table: not 'rgb')."""
    try:
        return COLORMAPS[name]
    except KeyError:
        if name == RGB:
            raise UnknownColormap(
                "'rgb' passes 8-bit bands through and has no colour table; maps with one: "
                + ", ".join(COLORMAPS)
            ) from None
        raise UnknownColormap(
            f"unknown colour map {name!r}; accepted: {', '.join(NAMES)}"
        ) from None


def colormap_lut(name: str) -> np.ndarray:
    """(256, 4) uint8 RGBA table of a colour map; entry 255 is no data (transparent)."""
    return colormap(name).lut


def colormap_index(name: str, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """uint8 table indices of `values` (any shape) in colour map `name`; 255 = no data."""
    return colormap(name).index(values, mask)


def rgb8(data: np.ndarray) -> np.ndarray:
    """The 'rgb' passthrough: (bands, rows, cols) values as uint8, rounded and clipped to
    0…255 (NaN → 0)."""
    out = np.nan_to_num(np.asarray(data, np.float32), nan=0.0)
    np.clip(out, 0, 255, out=out)
    return np.rint(out).astype(np.uint8)


LEGEND_WIDTH, LEGEND_HEIGHT = 300, 58
_BAR = (12, 22, 288, 36)  # left, top, right, bottom (px)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@lru_cache(maxsize=16)
def legend_png(name: str) -> bytes:
    """A 300×58 PNG legend of a colour map: title, horizontal colour bar, labelled ticks."""
    cm = colormap(name)
    left, top, right, bottom = _BAR
    img = np.full((LEGEND_HEIGHT, LEGEND_WIDTH, 3), 255, np.uint8)
    cols = np.linspace(0, LEVELS - 1, right - left).round().astype(int)
    img[top:bottom, left:right] = cm.lut[cols, 2::-1][None]  # RGB → BGR
    cv2.rectangle(img, (left - 1, top - 1), (right, bottom), (0, 0, 0), 1)
    cv2.putText(img, cm.title, (left, top - 7), _FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for value, label in cm.ticks:
        x = left + round((value - cm.low) / (cm.high - cm.low) * (right - left - 1))
        cv2.line(img, (x, bottom), (x, bottom + 3), (0, 0, 0), 1)
        (w, _), _ = cv2.getTextSize(label, _FONT, 0.35, 1)
        tx = min(max(x - w // 2, 1), LEGEND_WIDTH - w - 1)
        cv2.putText(img, label, (tx, bottom + 15), _FONT, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError(f"could not encode the {name} legend")
    return buf.tobytes()
