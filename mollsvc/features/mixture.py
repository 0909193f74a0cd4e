"""Gaussian-mixture memberships: soft clusters that let a linear model carve non-linear regions.

Fitting uses scikit-learn's GaussianMixture (full covariances) on a subsample; memberships
on whole rasters are computed here from the fitted parameters, chunked and in float32,
equal to `GaussianMixture.predict_proba`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sklearn.mixture import GaussianMixture

CHUNK = 1 << 16


@dataclass(frozen=True)
class MixtureModel:
    """Fitted mixture: weights (c,), means (c, d), Cholesky factors of precisions (c, d, d)."""

    weights: np.ndarray
    means: np.ndarray
    precisions_cholesky: np.ndarray

    @classmethod
    def fit(cls, samples: np.ndarray, components: int, seed: int) -> MixtureModel:
        """Fit to samples (n, d) with a fixed seed (reproducible)."""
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

    def memberships(self, x: np.ndarray) -> np.ndarray:
        """Posterior component probabilities of points stored feature-major.

        x (d, n) → (c, n) float32, columns sum to 1; equals `predict_proba(x.T).T`.
        log p(c | x) ∝ log w_c + log|L_c| − ½‖L_cᵀ(x − μ_c)‖², L_c the precision Cholesky
        factor; all components in one (c·d, d) × (d, n) product per chunk. Call with BLAS
        limited to one thread when running several in parallel (small products).
        """
        c, d = self.means.shape
        factors = np.concatenate([f.T for f in self.precisions_cholesky]).astype(np.float32)
        shifts = np.concatenate(
            [f.T @ m for m, f in zip(self.means, self.precisions_cholesky, strict=True)]
        ).astype(np.float32)[:, None]
        log_det = np.log(np.diagonal(self.precisions_cholesky, axis1=1, axis2=2)).sum(axis=1)
        const = (np.log(self.weights) + log_det - 0.5 * d * np.log(2 * np.pi)).astype(np.float32)
        n = x.shape[1]
        out = np.empty((c, n), np.float32)
        for start in range(0, n, CHUNK):
            xs = x[:, start : start + CHUNK].astype(np.float32, copy=False)
            y = factors @ xs
            y -= shifts
            y *= y
            logp = y.reshape(c, d, -1).sum(axis=1)
            logp *= np.float32(-0.5)
            logp += const[:, None]
            logp -= logp.max(axis=0, keepdims=True)
            np.exp(logp, out=logp)
            logp /= logp.sum(axis=0, keepdims=True)
            out[:, start : start + xs.shape[1]] = logp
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
