"""Texture features: a Gabor filter bank and windowed intensity statistics.

Sizes are in pixels here; callers convert from metres with the scene resolution.
Filtering an array shaped (rows, cols) is exact in its interior (farther than the filter
radius from the edge); callers pad with a halo of real or reflected pixels.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np
from numba import njit


def gabor_radius(wavelength_px: float) -> int:
    """Half-size in px of the Gabor kernels for a wavelength (3 σ of the envelope, σ = 0.56 λ)."""
    return math.ceil(3 * 0.56 * wavelength_px)


def gabor_kernels(wavelength_px: float, orientations: int = 10) -> np.ndarray:
    """Complex Gabor kernels at `orientations` evenly spaced angles in [0, π).

    Kernel θ: exp(-(x² + y²) / 2σ²) · exp(i 2π x_θ / λ), σ = 0.56 λ (one-octave bandwidth),
    x_θ = x cos θ + y sin θ; the real part is made zero-mean (flat areas respond 0) and both
    parts are normalised by the envelope's sum (responses are in intensity units).
    Shape (orientations, 2r+1, 2r+1) complex128, r = `gabor_radius`.
    """
    sigma = 0.56 * wavelength_px
    r = gabor_radius(wavelength_px)
    y, x = np.mgrid[-r : r + 1, -r : r + 1].astype(np.float64)
    envelope = np.exp(-(x**2 + y**2) / (2 * sigma**2))
    kernels = []
    for theta in np.arange(orientations) * math.pi / orientations:
        phase = 2 * math.pi * (x * math.cos(theta) + y * math.sin(theta)) / wavelength_px
        real = envelope * np.cos(phase)
        real -= envelope * (real.sum() / envelope.sum())
        kernels.append((real + 1j * envelope * np.sin(phase)) / envelope.sum())
    return np.stack(kernels)


@lru_cache(maxsize=8)
def _gabor_factors(wavelength_px: float, orientations: int) -> list[tuple]:
    """1-D factors of the bank, grouped so orientations θ and π − θ share their work.

    With a circular envelope the complex kernel is separable: g_θ(x, y) = a_θ(x) b_θ(y),
    a_θ(x) = e(x) exp(i k cos θ x), b_θ(y) = e(y) exp(i k sin θ y), e Gaussian. For π − θ,
    a is conjugated and b unchanged. Returns [(a, b, dc_θ, dc_π−θ or None)], where dc is the
    weight of the envelope subtracted from the real part to make it zero-mean. Cached (the
    same bank serves every block); callers must not modify the arrays.
    """
    sigma = 0.56 * wavelength_px
    r = gabor_radius(wavelength_px)
    x = np.arange(-r, r + 1, dtype=np.float64)
    env = np.exp(-(x**2) / (2 * sigma**2))
    k = 2 * math.pi / wavelength_px
    angles = np.arange(orientations) * math.pi / orientations
    groups, used = [], set()
    for i, theta in enumerate(angles):
        if i in used:
            continue
        mirror = next(
            (j for j in range(i + 1, orientations) if math.isclose(angles[j], math.pi - theta)),
            None,
        )
        used |= {i} | ({mirror} if mirror is not None else set())
        a = env * np.exp(1j * k * math.cos(theta) * x)
        b = env * np.exp(1j * k * math.sin(theta) * x)
        dc = np.real(np.outer(b, a)).sum() / env.sum() ** 2
        dc_mirror = np.real(np.outer(b, np.conj(a))).sum() / env.sum() ** 2
        groups.append((a, b, dc, dc_mirror if mirror is not None else None))
    return groups


def _convolve_1d(image: np.ndarray, kernel: np.ndarray, axis: int, out: np.ndarray) -> np.ndarray:
    """`image` convolved with a real 1-D `kernel` along `axis` (1: along rows, 0: down columns),
    into `out`.

    A 1-D kernel given to cv2.filter2D runs one pass, where sepFilter2D with a unit second
    kernel runs two (measured 2–3× slower); OpenCV correlates, so the kernel is flipped.
    Writing into reused buffers avoids a fresh allocation (page faults) per pass.
    """
    flipped = np.ascontiguousarray(kernel[::-1], np.float32)
    shaped = flipped[None, :] if axis == 1 else flipped[:, None]
    return cv2.filter2D(image, cv2.CV_32F, shaped, dst=out, borderType=cv2.BORDER_REFLECT_101)


def _is_real(kernel: np.ndarray) -> bool:
    """True for a factor whose imaginary part vanishes (θ = 0 or π/2)."""
    return bool(np.abs(kernel.imag).max() <= 1e-12 * np.abs(kernel.real).max())


@njit(cache=True, nogil=True)
def _take_max(
    best: np.ndarray,
    rr: np.ndarray,
    ii: np.ndarray,
    ri: np.ndarray,
    ir: np.ndarray,
    blur: np.ndarray,
    dc: float,
    sign_ii: float,
    sign_ri: float,
    sign_ir: float,
    first: bool,
) -> None:
    """best = max(best, |(rr + sign_ii·ii − dc·blur) + i(sign_ri·ri + sign_ir·ir)|), in one
    pass (`first`: best = the magnitude). A sign of 0 drops a term (its array is not used
    for anything but must be finite).

    All arrays (rows, cols) float32 of one shape.
    """
    w = np.float32(dc)
    s_ii, s_ri, s_ir = np.float32(sign_ii), np.float32(sign_ri), np.float32(sign_ir)
    for r in range(best.shape[0]):
        for c in range(best.shape[1]):
            real = rr[r, c] + s_ii * ii[r, c] - w * blur[r, c]
            imag = s_ri * ri[r, c] + s_ir * ir[r, c]
            magnitude = np.sqrt(real * real + imag * imag)
            best[r, c] = magnitude if first else max(best[r, c], magnitude)


def gabor_max_response(
    intensity: np.ndarray, wavelength_px: float, orientations: int = 10
) -> np.ndarray:
    """Max over orientations of |intensity ∗ kernel_θ| for the kernels of `gabor_kernels`.

    `intensity` (rows, cols) float32 → (rows, cols) float32; exact away from the edges by
    `gabor_radius` (edges reflect). Separable 1-D passes: at most 6 per pair of orientations,
    fewer where a factor is real. With g = a(x) b(y), the row pass gives R + iI, the column
    pass (R + iI) ∗ b = (rr − ii) + i(ri + ir); the mirrored orientation (ā) gives
    (rr + ii) + i(ri − ir).
    """
    image = np.ascontiguousarray(intensity, np.float32)
    groups = _gabor_factors(wavelength_px, orientations)
    env = np.abs(groups[0][0])
    norm = np.float32(1.0 / env.sum() ** 2)
    buf = np.empty((7, *image.shape), np.float32)
    row_re, row_im, rr, ri, ir, ii, blur = buf
    _convolve_1d(_convolve_1d(image, env, 1, row_re), env, 0, blur)
    best = np.empty_like(image)  # written whole by the first _take_max
    first = True
    for a, b, dc, dc_mirror in groups:
        complex_a, complex_b = not _is_real(a), not _is_real(b)
        _convolve_1d(image, a.real, 1, row_re)
        _convolve_1d(row_re, b.real, 0, rr)
        if complex_b:
            _convolve_1d(row_re, b.imag, 0, ri)
        if complex_a:
            _convolve_1d(image, a.imag, 1, row_im)
            _convolve_1d(row_im, b.real, 0, ir)
            if complex_b:
                _convolve_1d(row_im, b.imag, 0, ii)
        # terms of real factors are zero: their sign is 0 and rr stands in for the array
        x_ri = ri if complex_b else rr
        x_ir = ir if complex_a else rr
        x_ii = ii if complex_a and complex_b else rr
        s_ri, s_ir = float(complex_b), float(complex_a)
        s_ii = float(complex_a and complex_b)
        _take_max(best, rr, x_ii, x_ri, x_ir, blur, dc, -s_ii, s_ri, s_ir, first)
        first = False
        if dc_mirror is not None:
            _take_max(best, rr, x_ii, x_ri, x_ir, blur, dc_mirror, s_ii, s_ri, -s_ir, False)
    best *= norm
    return best


def load_kernels() -> None:
    """Load the compiled kernels now rather than at their first real call: the first compiled
    call in a process imports numba's registries and loads the cache (~0.3 s), which the caller can
    overlap with I/O. Later kernels then load in milliseconds."""
    best = np.zeros((1, 1), np.float32)
    _take_max(best, best, best, best, best, best, 0.0, 1.0, 1.0, 1.0, True)


def window_mean_std(intensity: np.ndarray, size_px: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of intensity over a `size_px` × `size_px` box (odd size).

    (rows, cols) → two (rows, cols) float32; edges reflect (exact away from them by size//2).
    """
    values = intensity.astype(np.float64)
    kernel = (size_px, size_px)
    border = cv2.BORDER_REFLECT_101
    mean = cv2.blur(values, kernel, borderType=border)
    mean_sq = cv2.blur(values * values, kernel, borderType=border)
    std = np.sqrt(np.maximum(mean_sq - mean * mean, 0.0))
    return mean.astype(np.float32), std.astype(np.float32)


def odd_window(size_m: float, resolution_m: float) -> int:
    """The odd pixel count closest to `size_m` metres (at least 3)."""
    n = max(3, round(size_m / resolution_m))
    return n if n % 2 else n + 1
