"""Compiled kernel of prediction on stored features (numba, GIL released).

A vehicle's patch is predicted while sample batches are applied in other threads. Computed
with numpy, each block of cells was six calls, each giving up the GIL and queueing to take it
back behind those threads (11 blocks, 66 times, for a 75 m patch); this is one call that
holds it for none of its work.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

CELLS = 256
"""Cells per pass: the products of a pass (k+1 rows of CELLS float32) stay in L1."""


@njit(nogil=True, cache=True)
def predict_stored_cells(
    stored: np.ndarray,
    weights: np.ndarray,
    bias: np.ndarray,
    var_l: float,
    mean: np.ndarray,
    std: np.ndarray,
) -> None:
    """μ and σ_p of ln cost for every cell of band-major `stored` (k, n) (any real dtype).

    `weights` (m, k) float32 and `bias` (m,) float32 are the decode-folded rows of
    W = [L⁻ᵀ | β̂]ᵀ: r = weights @ x + bias, μ = r[m − 1] and, when m = k + 1,
    σ_p = sqrt(var_l + Σ_{i<k} r[i]²). Writes μ into `mean` (n,) and σ_p into `std` (n,)
    when m > 1 (else `std` is not touched)."""
    m, k = weights.shape
    n = stored.shape[1]
    r = np.empty((m, CELLS), np.float32)
    x = np.empty((k, CELLS), np.float32)
    for start in range(0, n, CELLS):
        width = min(CELLS, n - start)
        for i in range(k):
            for j in range(width):
                x[i, j] = stored[i, start + j]
        for row in range(m):
            for j in range(width):
                r[row, j] = bias[row]
            for i in range(k):
                w = weights[row, i]
                for j in range(width):
                    r[row, j] += w * x[i, j]
        for j in range(width):
            mean[start + j] = r[m - 1, j]
        if m > 1:
            for j in range(width):
                v = np.float32(var_l)
                for row in range(m - 1):
                    v += r[row, j] * r[row, j]
                std[start + j] = math.sqrt(v)
