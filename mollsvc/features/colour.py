"""Colour and intensity features of overhead imagery.

Inputs are float32 arrays in [0, 1]: RGB shaped (3, rows, cols), intensity and near-infrared
(rows, cols).
"""

from __future__ import annotations

import cv2
import numpy as np


def _interleaved(rgb: np.ndarray) -> np.ndarray:
    """(3, rows, cols) → (rows, cols, 3) contiguous, as OpenCV's colour conversions take it
    (cv2.merge: ~5× faster than a numpy transpose copy)."""
    return cv2.merge([np.ascontiguousarray(band, np.float32) for band in rgb])


def hsv_features(rgb: np.ndarray) -> dict[str, np.ndarray]:
    """HSV with hue as (sin h, cos h) — hue is an angle, so never used raw.

    `rgb` (3, rows, cols) float32 in [0, 1] → hue_sin, hue_cos in [-1, 1]; saturation and
    value in [0, 1]; each (rows, cols) float32. Grey pixels (s = 0) get hue 0.
    """
    hue, saturation, value = cv2.split(cv2.cvtColor(_interleaved(rgb), cv2.COLOR_RGB2HSV))
    hue_cos, hue_sin = cv2.polarToCart(None, hue, angleInDegrees=True)
    return {"hue_sin": hue_sin, "hue_cos": hue_cos, "saturation": saturation, "value": value}


def lab_ab(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """CIELAB a* (green → red) and b* (blue → yellow) of (3, rows, cols) float32 sRGB in
    [0, 1] (D65) → two (rows, cols) float32, about [-128, 127]."""
    _, a, b = cv2.split(cv2.cvtColor(_interleaved(rgb), cv2.COLOR_RGB2Lab))
    return a, b


def ndvi(red: np.ndarray, nir: np.ndarray) -> np.ndarray:
    """Normalised difference vegetation index (NIR − R) / (NIR + R) of (rows, cols) float32
    reflectances in [0, 1] → (rows, cols) float32 in [-1, 1]; 0 where both are 0."""
    red = red.astype(np.float32, copy=False)
    nir = nir.astype(np.float32, copy=False)
    total = nir + red
    out = np.zeros_like(total)
    np.divide(nir - red, total, out=out, where=total > 0)
    return out


def grey_intensity(rgb: np.ndarray) -> np.ndarray:
    """Luma 0.299 R + 0.587 G + 0.114 B of (3, rows, cols) float32 RGB → (rows, cols) float32."""
    return cv2.cvtColor(_interleaved(rgb), cv2.COLOR_RGB2GRAY)


def to_unit_float(data: np.ndarray) -> np.ndarray:
    """Integer imagery scaled by its dtype's maximum (float imagery clipped) to float32 [0, 1]."""
    if np.issubdtype(data.dtype, np.integer):
        return data.astype(np.float32) * np.float32(1.0 / np.iinfo(data.dtype).max)
    return np.clip(data.astype(np.float32), 0.0, 1.0)
