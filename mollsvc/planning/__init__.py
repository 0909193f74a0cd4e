"""Least-cost route planning on cost grids: exact 8/16-connected paths, pure arrays."""

from mollsvc.planning.grid_paths import (
    GridPath,
    GridSearch,
    InvalidEndpoint,
    NoPath,
    cost_to_go,
    least_cost_path,
    offsets,
    path_cost,
    step_lengths,
)
from mollsvc.planning.legs import CostReader, Crop, Leg, crop_around, plan_leg

__all__ = [
    "CostReader",
    "Crop",
    "GridPath",
    "GridSearch",
    "InvalidEndpoint",
    "Leg",
    "NoPath",
    "cost_to_go",
    "crop_around",
    "least_cost_path",
    "offsets",
    "path_cost",
    "plan_leg",
    "step_lengths",
]
