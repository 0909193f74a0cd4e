"""Gaussian-mixture memberships: soft clusters that let a linear model carve non-linear regions.

Fitting uses scikit-learn's GaussianMixture (full covariances) on a subsample; memberships
on whole rasters are computed here from the fitted parameters, chunked and in float32,
equal to `GaussianMixture.predict_proba`.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from dataclasses import dataclass
from functools import cache

import numpy as np
from numba import njit
from sklearn.mixture import GaussianMixture
from threadpoolctl import ThreadpoolController


@cache
def _threadpools() -> ThreadpoolController:
    return ThreadpoolController()


def one_blas_thread() -> AbstractContextManager:
    """Context in which BLAS/OpenMP pools run one thread. The controller is built once:
    each `threadpool_limits()` call rescans the loaded libraries (~35 ms)."""
    return _threadpools().limit(limits=1)


CHUNK = 1 << 13
"""Pixels per step: the step's temporaries (a few × components × CHUNK float32) stay in cache."""


@njit(cache=True, nogil=True)
def _half_mahalanobis(
    x: np.ndarray,
    factors: np.ndarray,
    shifts: np.ndarray,
    out: np.ndarray,
    start: int,
    stop: int,
    y: np.ndarray,
) -> None:
    """out[c, p] = -½ ‖U_cᵀ x_p − s_c‖² for pixels start ≤ p < stop of x (d, n), U (c, d, d)
    upper triangular, s (c, d); `y` is scratch of at least stop − start floats.

    Pixels are the innermost loop (vectorised); U_c's lower triangle (zeros) is skipped.
    """
    c_count, d = shifts.shape
    m = stop - start
    for c in range(c_count):
        acc = out[c, start:stop]
        acc[:] = 0.0
        for j in range(d):
            y[:m] = -shifts[c, j]
            for i in range(j + 1):
                u = factors[c, i, j]
                row = x[i, start:stop]
                for p in range(m):
                    y[p] += u * row[p]
            for p in range(m):
                acc[p] += y[p] * y[p]
        for p in range(m):
            acc[p] *= np.float32(-0.5)


@dataclass(frozen=True)
class MixtureModel:
    """Fitted mixture: weights (c,), means (c, d), upper-triangular Cholesky factors U_c of
    the precisions (c, d, d), precision_c = U_c U_cᵀ."""

    weights: np.ndarray
    means: np.ndarray
    precisions_cholesky: np.ndarray

    def __post_init__(self) -> None:
        if np.any(np.tril(self.precisions_cholesky, -1)):
            raise ValueError("precision Cholesky factors must be upper triangular")

    @classmethod
    def fit(cls, samples: np.ndarray, components: int, seed: int) -> MixtureModel:
        """Fit to samples (n, d) with a fixed seed (reproducible).

        BLAS runs on one thread: for these small products its threads cost more than they
        give (measured 0.4 s vs 1.9 s for 20 000 × 7 samples on 2 cores, same result).
        """
        with one_blas_thread():
            gmm = GaussianMixture(
                n_components=components, covariance_type="full", random_state=seed, reg_covar=1e-4
            ).fit(samples.astype(np.float64))
        return cls(gmm.weights_, gmm.means_, gmm.precisions_cholesky_)

    @property
    def components(self) -> int:
        return len(self.weights)

    def to_sklearn(self) -> GaussianMixture:
        """An equivalent fitted scikit-learn estimator (for checks and interop)."""
        gmm = GaussianMixture(n_components=self.components, covariance_type="full")
        gmm.weights_ = self.weights
        gmm.means_ = self.means
        gmm.precisions_cholesky_ = self.precisions_cholesky
        gmm.precisions_ = np.einsum(
            "cij,ckj->cik", self.precisions_cholesky, self.precisions_cholesky
        )
        gmm.covariances_ = np.linalg.inv(gmm.precisions_)
        return gmm

    def memberships(self, x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Posterior component probabilities of points stored feature-major.

        x (d, n) → (c, n) float32 (written into `out` when given), columns sum to 1; equals
        `predict_proba(x.T).T`.
        log p(c | x) ∝ log w_c + log|U_c| − ½‖U_cᵀ(x − μ_c)‖², U_c the upper-triangular
        Cholesky factor of the precision (scikit-learn's convention); the quadratic forms
        are one fused, GIL-free kernel over chunks of pixels, the normalisation numpy's.
        """
        c, d = self.means.shape
        factors = self.precisions_cholesky.astype(np.float32)
        shifts = np.einsum("cij,ci->cj", self.precisions_cholesky, self.means).astype(np.float32)
        log_det = np.log(np.diagonal(self.precisions_cholesky, axis1=1, axis2=2)).sum(axis=1)
        const = (np.log(self.weights) + log_det - 0.5 * d * np.log(2 * np.pi)).astype(np.float32)
        n = x.shape[1]
        out = np.empty((c, n), np.float32) if out is None else out
        x = np.ascontiguousarray(x, np.float32)
        scratch = np.empty(CHUNK, np.float32)
        for start in range(0, n, CHUNK):
            stop = min(start + CHUNK, n)
            _half_mahalanobis(x, factors, shifts, out, start, stop, scratch)
            logp = out[:, start:stop]
            logp += const[:, None]
            logp -= logp.max(axis=0, keepdims=True)
            np.exp(logp, out=logp)
            logp /= logp.sum(axis=0, keepdims=True)
        return out

    def to_dict(self) -> dict:
        return {
            "weights": self.weights.tolist(),
            "means": self.means.tolist(),
            "precisions_cholesky": self.precisions_cholesky.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> MixtureModel:
        return cls(
            np.asarray(d["weights"], np.float64),
            np.asarray(d["means"], np.float64),
            np.asarray(d["precisions_cholesky"], np.float64),
        )
