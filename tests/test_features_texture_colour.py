"""Colour and texture features against independent references.

References: Python's `colorsys` for HSV, scikit-image's `rgb2lab` for CIELAB,
`scipy.ndimage.convolve` with the documented 2-D Gabor kernels for the filter bank, and
`scipy.ndimage.uniform_filter` for window statistics.
"""

from __future__ import annotations

import colorsys
import math
from pathlib import Path

import numpy as np
import pytest
import rasterio
import scipy.ndimage as ndi
from skimage.color import rgb2lab

from mollsvc.features import BlockInputs, FeatureParams, raw_feature_names, raw_features
from mollsvc.features.colour import grey_intensity, hsv_features, lab_ab, to_unit_float
from mollsvc.features.texture import (
    gabor_kernels,
    gabor_max_response,
    gabor_radius,
    odd_window,
    window_mean_std,
)


def real_grey_crop(shared_data: Path, rows: slice, cols: slice) -> np.ndarray:
    """Luma (rows, cols) float64 in [0, 1] of a crop of a real Dubai satellite image."""
    with rasterio.open(shared_data / "dubai" / "tile_1" / "images" / "image_part_001.jpg") as ds:
        rgb = ds.read()[:, rows, cols].astype(np.float64) / 255.0
    return 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]


def random_rgb_with_greys(n: int, seed: int) -> np.ndarray:
    """(3, 1, n) float32 pixels: random colours, then greys, black and white (s = 0 cases)."""
    rng = np.random.default_rng(seed)
    rgb = rng.random((3, n)).astype(np.float32)
    rgb[:, : n // 10] = rng.random(n // 10).astype(np.float32)  # r = g = b
    rgb[:, n // 10] = 0.0
    rgb[:, n // 10 + 1] = 1.0
    rgb[:, n // 10 + 2 : n // 5] = np.round(rgb[:, n // 10 + 2 : n // 5] * 4) / 4  # ties
    return rgb[:, None, :]


def test_hsv_features_equal_colorsys_with_hue_as_an_angle():
    rgb = random_rgb_with_greys(5000, seed=3)
    feats = hsv_features(rgb)
    ref = np.array([colorsys.rgb_to_hsv(*map(float, px)) for px in rgb[:, 0, :].T])
    angle = 2 * np.pi * ref[:, 0]
    np.testing.assert_allclose(feats["hue_sin"][0], np.sin(angle), atol=2e-5)
    np.testing.assert_allclose(feats["hue_cos"][0], np.cos(angle), atol=2e-5)
    np.testing.assert_allclose(feats["saturation"][0], ref[:, 1], atol=1e-5)
    np.testing.assert_allclose(feats["value"][0], ref[:, 2], atol=1e-6)
    assert all(f.dtype == np.float32 and f.shape == (1, 5000) for f in feats.values())


def test_grey_pixels_have_zero_saturation_and_hue_angle_zero():
    grey = np.linspace(0.0, 1.0, 11, dtype=np.float32)
    rgb = np.stack([grey, grey, grey])[:, None, :]
    feats = hsv_features(rgb)
    np.testing.assert_array_equal(feats["saturation"][0], 0.0)
    np.testing.assert_allclose(feats["hue_sin"][0], 0.0, atol=1e-7)
    np.testing.assert_allclose(feats["hue_cos"][0], 1.0, atol=1e-7)
    np.testing.assert_allclose(feats["value"][0], grey, atol=1e-7)


def test_grey_intensity_is_rec601_luma_and_unit_float_scales_by_dtype_max():
    rng = np.random.default_rng(5)
    stored = rng.integers(0, 65536, (3, 7, 9), dtype=np.uint16)
    rgb = to_unit_float(stored)
    np.testing.assert_allclose(rgb, stored / 65535.0, rtol=1e-6)
    luma = 0.299 * rgb[0] + 0.587 * rgb[1] + 0.114 * rgb[2]
    np.testing.assert_allclose(grey_intensity(rgb), luma, atol=1e-6)
    np.testing.assert_array_equal(to_unit_float(np.array([-0.5, 0.25, 2.0])), [0.0, 0.25, 1.0])


@pytest.mark.parametrize(("wavelength_px", "orientations"), [(4.0, 10), (3.3, 7), (6.5, 4)])
def test_gabor_max_response_equals_max_of_direct_2d_convolutions_even_at_edges(
    shared_data, wavelength_px, orientations
):
    intensity = real_grey_crop(shared_data, slice(200, 330), slice(300, 470))
    kernels = gabor_kernels(wavelength_px, orientations)
    r = gabor_radius(wavelength_px)
    assert kernels.shape == (orientations, 2 * r + 1, 2 * r + 1)
    responses = [
        np.abs(
            ndi.convolve(intensity, k.real, mode="mirror")
            + 1j * ndi.convolve(intensity, k.imag, mode="mirror")
        )
        for k in kernels
    ]
    reference = np.max(responses, axis=0)
    ours = gabor_max_response(intensity.astype(np.float32), wavelength_px, orientations)
    assert ours.dtype == np.float32 and ours.shape == intensity.shape
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-5)
    assert reference.max() > 0.02  # real texture, not a flat crop


def test_gabor_kernels_have_zero_mean_real_part_and_unit_envelope_gain():
    kernels = gabor_kernels(5.0, 6)
    np.testing.assert_allclose(kernels.real.sum(axis=(1, 2)), 0.0, atol=1e-12)
    # cos = (e^{ikx} + e^{-ikx}) / 2 and the kernel passes e^{ikx} with unit gain: |response| = ½
    x = np.mgrid[0:96, 0:96][1].astype(np.float64)
    wave = np.cos(2 * math.pi * x / 5.0)
    response = np.abs(
        ndi.convolve(wave, kernels[0].real, mode="mirror")
        + 1j * ndi.convolve(wave, kernels[0].imag, mode="mirror")
    )
    np.testing.assert_allclose(response[20:76, 20:76], 0.5, atol=1e-3)


def test_flat_intensity_has_no_gabor_response():
    flat = np.full((64, 80), 0.37, np.float32)
    np.testing.assert_allclose(gabor_max_response(flat, 4.0, 10), 0.0, atol=1e-6)


@pytest.mark.parametrize("size_px", [3, 9, 11])
def test_window_mean_std_equal_uniform_filter_moments(shared_data, size_px):
    intensity = real_grey_crop(shared_data, slice(0, 150), slice(0, 170))
    mean_ref = ndi.uniform_filter(intensity, size_px, mode="mirror")
    sq_ref = ndi.uniform_filter(intensity**2, size_px, mode="mirror")
    std_ref = np.sqrt(np.maximum(sq_ref - mean_ref**2, 0.0))
    mean, std = window_mean_std(intensity.astype(np.float32), size_px)
    assert mean.dtype == std.dtype == np.float32
    np.testing.assert_allclose(mean, mean_ref, atol=1e-6)
    np.testing.assert_allclose(std, std_ref, atol=1e-5)


def test_odd_window_is_the_nearest_odd_pixel_count_of_at_least_three():
    assert odd_window(5.0, 0.5) == 11
    assert odd_window(5.0, 0.6) == 9
    assert odd_window(2.0, 1.0) == 3
    assert odd_window(0.1, 1.0) == 3
    assert odd_window(4.0, 1.0) == 5


def test_lab_ab_equals_scikit_image_cielab():
    """Within 0.5 of scikit-image's a*, b* (D65; OpenCV's float conversion rounds its
    constants differently), on random colours, greys, black and white."""
    rgb = random_rgb_with_greys(4000, seed=5)
    a, b = lab_ab(rgb)
    ref = rgb2lab(np.moveaxis(rgb, 0, -1).astype(np.float64))
    assert a.dtype == b.dtype == np.float32
    np.testing.assert_allclose(a, ref[..., 1], atol=0.5)
    np.testing.assert_allclose(b, ref[..., 2], atol=0.5)


def test_context_windows_add_intensity_moments_and_lab_means_over_each(shared_data):
    """context_m (1 m and 10 m at 0.5 m: 3 and 21 px): per window mean_/std_ of the luma and
    lab_a_/lab_b_ means, equal to uniform filters of the luma and of scikit-image's a*/b*
    (mirrored edges); the halo covers the widest window; bad windows are refused."""
    with rasterio.open(shared_data / "dubai" / "tile_1" / "images" / "image_part_001.jpg") as ds:
        rgb = ds.read()[:, :120, :140].astype(np.float32) / np.float32(255.0)
    params = FeatureParams(context_m=(1, 10))
    names = raw_feature_names(("image",), params)
    assert names[-8:] == (
        "mean_1m", "std_1m", "lab_a_1m", "lab_b_1m", "mean_10m", "std_10m", "lab_a_10m",
        "lab_b_10m",
    )  # fmt: skip
    assert raw_feature_names(("image",), FeatureParams()) == names[:-8]
    raw = raw_features(BlockInputs(valid=np.ones(rgb.shape[1:], bool), rgb=rgb), params, 0.5)
    assert raw.shape == (len(names), 120, 140)
    grey = grey_intensity(rgb).astype(np.float64)
    lab = rgb2lab(np.moveaxis(rgb, 0, -1).astype(np.float64))
    for metres, size in ((1, 3), (10, 21)):
        mean = ndi.uniform_filter(grey, size, mode="mirror")
        std = np.sqrt(np.maximum(ndi.uniform_filter(grey**2, size, mode="mirror") - mean**2, 0))
        got = dict(zip(names, raw, strict=True))
        np.testing.assert_allclose(got[f"mean_{metres}m"], mean, atol=1e-5)
        np.testing.assert_allclose(got[f"std_{metres}m"], std, atol=1e-4)
        for band, ch in (("a", 1), ("b", 2)):
            ref = ndi.uniform_filter(lab[..., ch], size, mode="mirror")
            np.testing.assert_allclose(got[f"lab_{band}_{metres}m"], ref, atol=0.5)
    assert params.halo_px(0.5) == 10 > FeatureParams().halo_px(0.5)  # the Gabor's, 7 px
    assert raw_feature_names(("bw",), params)[-4:] == ("mean_1m", "std_1m", "mean_10m", "std_10m")
    for bad in [(0,), (3, 3), (5,), (float("nan"),)]:
        with pytest.raises(ValueError, match="context"):
            FeatureParams(context_m=bad)
