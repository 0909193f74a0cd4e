"""Elevation features: slope, roughness, height above ground and its soft steps.

Inputs are (rows, cols) float32 elevations in metres on a grid of `resolution_m` metres.
Exact away from the edges by the window radius (slope: 1 px); callers pad with a halo.
"""

from __future__ import annotations

import numpy as np

from mollsvc.features.texture import window_mean_std


def slope_degrees(elevation: np.ndarray, resolution_m: float) -> np.ndarray:
    """Terrain slope in degrees from central differences (edges: one-sided)."""
    dz_drow, dz_dcol = np.gradient(elevation.astype(np.float64), resolution_m)
    return np.degrees(np.arctan(np.hypot(dz_drow, dz_dcol))).astype(np.float32)


def roughness(surface: np.ndarray, size_px: int) -> np.ndarray:
    """Standard deviation of surface height (m) over a `size_px` window."""
    return window_mean_std(surface, size_px)[1]


def height_above_ground(dsm: np.ndarray, dtm: np.ndarray) -> np.ndarray:
    """DSM − DTM in metres (objects: vegetation, buildings)."""
    return (dsm.astype(np.float32) - dtm.astype(np.float32)).astype(np.float32)


def height_steps(hag: np.ndarray, steps_m: tuple[float, ...]) -> list[np.ndarray]:
    """For each height t (m), a soft step of the height above ground `hag` (m): the
    logistic 1 / (1 + exp(−(hag − t) / (t/4))), 0 well below t, ½ at t, 1 well above (float32)."""
    height = np.asarray(hag, np.float32)  # no copy for the float32 DSM − DTM
    out = []
    for t in steps_m:
        z = np.clip((height - np.float32(t)) * np.float32(4.0 / t), -60.0, 60.0)
        out.append((1.0 / (1.0 + np.exp(-z))).astype(np.float32, copy=False))
    return out


def fill_missing(elevation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elevation with NaNs replaced by the mean of the valid cells (0 if none), and validity."""
    valid = np.isfinite(elevation)
    if valid.all():
        return elevation.astype(np.float32), valid
    fill = float(elevation[valid].mean()) if valid.any() else 0.0
    return np.where(valid, elevation, fill).astype(np.float32), valid
