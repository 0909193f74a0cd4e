"""The overhead feature stack of one block of a scene (pure arrays; no I/O).

Raw features (on the scene grid, float32):
- colour imagery: hue_sin, hue_cos, saturation, value; with a near-infrared band (4-band
  imagery such as NAIP: input "nir") also ndvi;
- B&W imagery: intensity;
- texture of the intensity (B&W if given, else luma of the colour; a scene of elevation
  only: its height above ground, else its surface, in metres — `texture_layer`): gabor
  (max response over the bank), mean_<w>m and std_<w>m over a w-metre window;
- context, for every window c of `context_m`: mean_<c>m and std_<c>m of the intensity and,
  for colour imagery, lab_a_<c>m and lab_b_<c>m, the CIELAB a*/b* means;
- elevation: slope (degrees, of the ground: DTM, else DEM, else DSM), roughness (std of the
  surface: DSM, else DEM, else DTM, over the window), hag (DSM − DTM, when both are given)
  and, for each height t of `height_steps_m`, hag_over_<t>m (a soft step of hag at t).
The stack is the raw features rescaled to [-1, 1], the mixture memberships, and a constant 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mollsvc.features.colour import grey_intensity, hsv_features, lab_ab, ndvi
from mollsvc.features.elevation import (
    height_above_ground,
    height_steps,
    roughness,
    slope_degrees,
)
from mollsvc.features.featureset import FeatureParams, FeatureSet
from mollsvc.features.texture import gabor_max_response, odd_window, window_mean_std


@dataclass
class BlockInputs:
    """One block's input layers on the scene grid (all (rows, cols) unless stated).

    rgb (3, rows, cols) float32 in [0, 1]; nir (the colour imagery's near-infrared band)
    and bw float32 in [0, 1]; dem/dsm/dtm float32 metres with gaps already filled; valid
    bool — where every input has data.
    """

    valid: np.ndarray
    rgb: np.ndarray | None = None
    nir: np.ndarray | None = None
    bw: np.ndarray | None = None
    dem: np.ndarray | None = None
    dsm: np.ndarray | None = None
    dtm: np.ndarray | None = None


def raw_feature_names(inputs: tuple[str, ...], params: FeatureParams) -> tuple[str, ...]:
    """Names of the raw features computed from scene layers `inputs`."""
    window = f"{params.window_m:g}m"
    names: list[str] = []
    if "image" in inputs:
        names += ["hue_sin", "hue_cos", "saturation", "value"]
    if "nir" in inputs:
        names.append("ndvi")
    if "bw" in inputs:
        names.append("intensity")
    names += ["gabor", f"mean_{window}", f"std_{window}"]
    for c in params.context_m:
        names += [f"mean_{c:g}m", f"std_{c:g}m"]
        if "image" in inputs:
            names += [f"lab_a_{c:g}m", f"lab_b_{c:g}m"]
    elevation = [k for k in ("dem", "dsm", "dtm") if k in inputs]
    if elevation:
        names += ["slope", "roughness"]
    if "dsm" in inputs and "dtm" in inputs:
        names.append("hag")
        names += [f"hag_over_{t:g}m" for t in params.height_steps_m]
    return tuple(names)


def raw_features(block: BlockInputs, params: FeatureParams, resolution_m: float) -> np.ndarray:
    """Raw features (k_raw, rows, cols) float32, in the order of `raw_feature_names`."""
    out: list[np.ndarray] = []
    if block.rgb is not None:
        out += list(hsv_features(block.rgb[:3]).values())
    if block.nir is not None:
        out.append(ndvi(block.rgb[0], block.nir))
    if block.bw is not None:
        out.append(block.bw)
    intensity = texture_layer(block)
    out.append(
        gabor_max_response(
            intensity, params.gabor_wavelength_px(resolution_m), params.gabor_orientations
        )
    )
    window = params.window_px(resolution_m)
    out += list(window_mean_std(intensity, window))
    if params.context_m:
        ab = lab_ab(block.rgb[:3]) if block.rgb is not None else None
        for c in params.context_m:
            size = odd_window(c, resolution_m)
            out += list(window_mean_std(intensity, size))
            if ab is not None:
                out += [window_mean_std(band, size)[0] for band in ab]
    ground = next((e for e in (block.dtm, block.dem, block.dsm) if e is not None), None)
    if ground is not None:
        out.append(slope_degrees(ground, resolution_m))
        out.append(roughness(_surface(block), window))
    if block.dsm is not None and block.dtm is not None:
        hag = height_above_ground(block.dsm, block.dtm)
        out.append(hag)
        out += height_steps(hag, params.height_steps_m)
    return np.stack(out).astype(np.float32, copy=False)


def texture_layer(block: BlockInputs) -> np.ndarray:
    """What texture and context features are computed on: the B&W imagery, else the luma
    of the colour imagery, else (a scene of elevation only, e.g. LiDAR) the height above
    ground DSM − DTM in metres, else the surface elevation (DSM, else DEM, else DTM)."""
    if block.bw is not None:
        return block.bw
    if block.rgb is not None:
        return grey_intensity(block.rgb[:3])
    if block.dsm is not None and block.dtm is not None:
        return height_above_ground(block.dsm, block.dtm)
    surface = _surface(block)
    if surface is None:
        raise ValueError("features need imagery or elevation")
    return surface


def _surface(block: BlockInputs) -> np.ndarray | None:
    """The surface elevation (m): DSM, else DEM, else DTM; None without elevation."""
    return next((e for e in (block.dsm, block.dem, block.dtm) if e is not None), None)


def feature_stack(raw: np.ndarray, featureset: FeatureSet) -> np.ndarray:
    """Raw features (k_raw, rows, cols) → stack (k, rows, cols) float32 of `featureset.names`.

    Filled in place in one array (rescaled raw features, memberships, constant).
    """
    k_raw, rows, cols = raw.shape
    stack = np.empty((len(featureset.names), rows, cols), np.float32)
    scaled = featureset.rescale(raw, out=stack[:k_raw])
    c = featureset.mixture.components
    featureset.mixture.memberships(
        scaled.reshape(k_raw, -1), out=stack[k_raw : k_raw + c].reshape(c, -1)
    )
    stack[-1] = 1.0
    return stack
