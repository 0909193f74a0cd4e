"""Colour and intensity features of overhead imagery.

Inputs are float32 arrays in [0, 1]: RGB shaped (3, rows, cols), intensity (rows, cols).
"""

from __future__ import annotations

import cv2
import numpy as np


def hsv_features(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """HSV with hue as (sin h, cos h) — hue is an angle, so never used raw.

    `rgb` (3, rows, cols) float32 in [0, 1] → hue_sin, hue_cos in [-1, 1]; saturation and
    value in [0, 1]; each (rows, cols) float32. Grey pixels (s = 0) get hue 0.
    """
    hsv = cv2.cvtColor(np.ascontiguousarray(np.moveaxis(rgb, 0, -1)), cv2.COLOR_RGB2HSV)
    hue = np.deg2rad(hsv[..., 0])
    return {
        "hue_sin": np.sin(hue),
        "hue_cos": np.cos(hue),
        "saturation": hsv[..., 1].copy(),
        "value": hsv[..., 2].copy(),
    }


def grey_intensity(rgb: np.ndarray) -> np.ndarray:
    """Luma 0.299 R + 0.587 G + 0.114 B of (3, rows, cols) float32 RGB → (rows, cols) float32."""
    return cv2.cvtColor(np.ascontiguousarray(np.moveaxis(rgb, 0, -1)), cv2.COLOR_RGB2GRAY)


def to_unit_float(data: np.ndarray) -> np.ndarray:
    """Integer imagery scaled by its dtype's maximum (float imagery clipped) to float32 [0, 1]."""
    if np.issubdtype(data.dtype, np.integer):
        return data.astype(np.float32) * np.float32(1.0 / np.iinfo(data.dtype).max)
    return np.clip(data.astype(np.float32), 0.0, 1.0)
