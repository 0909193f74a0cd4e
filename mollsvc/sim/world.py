"""The simulated world: a real labelled scene and its ground-truth traversal cost.

Frames: the world lives on a scene grid (`GridSpec`: rows, cols; x, y metres in the
scene CRS). Classes come from a label raster (integer codes) or an RGB-coded mask with a
colour → class legend; a class → cost table gives each cell its true cost (a distance
ratio, 16 = road). Cells whose class is lethal are impassable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from mollsvc.costs import COST_MAX
from tiles.grid import GridSpec

DEFAULT_CLASS_COSTS: dict[str, float] = {
    # the suggested table of ../shared/data/README.md, by class name of each dataset
    "Road": 16.0,
    "impervious road": 16.0,
    "Land (unpaved)": 32.0,
    "barren": 32.0,
    "low vegetation": 48.0,
    "Unlabeled": 48.0,
    "Vegetation": 10000.0,
    "tree canopy": 10000.0,
    "Building": COST_MAX,
    "Water": COST_MAX,
    "water": COST_MAX,
    "impervious other": COST_MAX,
    # Chesapeake land cover (../shared/data/chesapeake/legend.json)
    "impervious (road)": 16.0,
    "barren land": 32.0,
    "low vegetation / field": 48.0,
    "tree canopy / forest": 10000.0,
    "impervious (other, incl. buildings)": COST_MAX,
    "no data": COST_MAX,
    # IGN LiDAR HD classes (../shared/data/ign_lidarhd/classes.json): the class of a cell's
    # highest point; "ground" holds roads and bare ground alike, "unclassified" is mostly
    # vehicles, walls, fences and street furniture
    "ground": 32.0,
    "low vegetation (<0.5 m)": 48.0,
    "medium vegetation (0.5-1.5 m)": 10000.0,
    "high vegetation (>1.5 m)": 10000.0,
    "bridge deck": 16.0,
    "building": COST_MAX,
    "unclassified": COST_MAX,
    "permanent above-ground structure (sursol perenne)": COST_MAX,
    "miscellaneous built structure": COST_MAX,
}
"""Ground-truth cost per class: road 16, unpaved/barren 32, low vegetation (and the Dubai
"Unlabeled" open ground) 48, trees and shrubs 10 000 (passable, crawling), buildings,
water and other structures lethal."""

LETHAL_COST = COST_MAX
"""A true cost at or above this is impassable (entering it is an intervention)."""


@dataclass(frozen=True)
class World:
    """Ground truth on a scene grid: cost (rows, cols) float32 distance ratio, classes
    (rows, cols) int16 index into `class_names`, the grid."""

    grid: GridSpec
    cost: NDArray[np.float32]
    classes: NDArray[np.int16]
    class_names: tuple[str, ...]
    class_costs: tuple[float, ...]

    def __post_init__(self) -> None:
        if self.cost.shape != self.grid.shape or self.classes.shape != self.grid.shape:
            raise ValueError(f"cost and classes must be {self.grid.shape} like the grid")

    @property
    def lethal(self) -> NDArray[np.bool_]:
        return self.cost >= LETHAL_COST

    def cost_at(self, x: float, y: float) -> float:
        """True cost of the cell holding (x, y) metres; lethal outside the grid."""
        r, c = self.grid.xy_to_rowcol(np.array([x]), np.array([y]))
        if not self.grid.contains(r, c)[0]:
            return float(LETHAL_COST)
        return float(self.cost[r[0], c[0]])


def world_from_classes(
    grid: GridSpec,
    classes: NDArray[np.integer],
    class_names: list[str],
    class_costs: dict[str, float] | None = None,
) -> World:
    """A world from class indices (rows, cols) into `class_names` and a class → cost
    table (default `DEFAULT_CLASS_COSTS`); every class present needs a cost."""
    table = DEFAULT_CLASS_COSTS if class_costs is None else class_costs
    missing = sorted({class_names[i] for i in np.unique(classes)} - set(table))
    if missing:
        raise ValueError(f"no cost for classes {missing}; give a class → cost table")
    costs = tuple(float(table.get(n, np.nan)) for n in class_names)
    lut = np.array(costs, np.float32)
    return World(grid, lut[classes], classes.astype(np.int16), tuple(class_names), costs)


def classes_from_rgb_mask(
    mask_path: Path, legend: dict[str, str], unknown: str = "Unlabeled"
) -> tuple[NDArray[np.int16], list[str]]:
    """Class indices from an RGB-coded mask with a legend {"(r, g, b)": class name};
    colours not in the legend (e.g. (0, 0, 0)) are `unknown`."""
    image = cv2.imread(str(mask_path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"cannot read the mask {mask_path}")
    rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    names = sorted(set(legend.values()) | {unknown})
    classes = np.full(rgb.shape[:2], names.index(unknown), np.int16)
    for colour, name in legend.items():
        code = tuple(int(v) for v in colour.strip("()").split(","))
        classes[(rgb == code).all(axis=-1)] = names.index(name)
    return classes, names


def read_legend(path: Path, key: str | None = None) -> dict[str, str]:
    """A legend JSON: {"(r, g, b)": class} for RGB masks or {"code": class} for label
    rasters — at the top level, under `key`, or under the file's only object value."""
    data = json.loads(Path(path).read_text())
    if key is not None:
        data = data[key]
    elif not all(isinstance(v, str) for v in data.values()):
        objects = [v for v in data.values() if isinstance(v, dict)]
        if len(objects) != 1:
            raise ValueError(f"{path}: give the legend's key (it holds several tables)")
        data = objects[0]
    return {str(k): str(v) for k, v in data.items()}


def classes_from_label_raster(
    path: Path, legend: dict[str, str]
) -> tuple[NDArray[np.int16], list[str]]:
    """Class indices from an integer label raster (first band) and {"code": class}."""
    import rasterio

    with rasterio.open(path) as ds:
        codes = ds.read(1)
    names = sorted(set(legend.values()))
    classes = np.full(codes.shape, -1, np.int16)
    for code, name in legend.items():
        classes[codes == int(code)] = names.index(name)
    if (classes < 0).any():
        unknown = sorted(set(np.unique(codes[classes < 0]).tolist()))
        raise ValueError(f"label codes {unknown} of {path} are not in the legend")
    return classes, names


def load_classes(path: Path, legend: dict[str, str]) -> tuple[NDArray[np.int16], list[str]]:
    """Classes of a labelled scene: an RGB mask if the legend's keys are colours, else an
    integer label raster."""
    if all(k.strip().startswith("(") for k in legend):
        return classes_from_rgb_mask(path, legend)
    return classes_from_label_raster(path, legend)


def sample_world(grid: GridSpec) -> World:
    """The bundled sample scene's world (its RGB mask and legend) on its scene grid."""
    from mollsvc.sample import sample_scene

    sample = sample_scene()
    legend = json.loads(Path(sample.legend).read_text())["mask_rgb_to_class"]
    classes, names = classes_from_rgb_mask(sample.labels, legend)
    if classes.shape != grid.shape:
        raise ValueError(f"the mask is {classes.shape}, the scene grid {grid.shape}")
    return world_from_classes(grid, classes, names)


def misregistered(world: World, offset_m: tuple[float, float]) -> World:
    """The world as the vehicle meets it when the imagery is offset by `offset_m` (east,
    north metres) from the vehicle's positions: vehicle-frame cell c holds what the imagery
    shows at c + shift (`shift_cells`); cells whose source is off the scene repeat the edge."""
    from mollsvc.service.missions import shift_cells

    d_row, d_col = shift_cells(*offset_m, world.grid.resolution)
    pad = max(abs(d_row), abs(d_col))
    rows, cols = world.grid.shape

    def shifted(a: NDArray) -> NDArray:
        p = np.pad(a, pad, mode="edge")
        return p[pad + d_row : pad + d_row + rows, pad + d_col : pad + d_col + cols].copy()

    return World(
        world.grid,
        shifted(world.cost),
        shifted(world.classes),
        world.class_names,
        world.class_costs,
    )
