"""Automatic relevance determination (Tipping; MacKay updates) on sufficient statistics.

The iteration mirrors scikit-learn's `ARDRegression(fit_intercept=False)` step for step
(same initialisation, update order, Gamma hyper-priors, pruning and stopping rule), so the
two agree on the same data, but reads only (G, b, yy, n, sy): each iteration is O(k³)
instead of O(n k²).

Naming: our α_k is the prior precision of β_k (scikit-learn's `lambda_`); the noise is a
variance σ² (scikit-learn's `alpha_` is its inverse).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from mollsvc.learning.blr import SufficientStats


@dataclass(frozen=True)
class ARDResult:
    """Outcome of `ard`.

    keep (k,) bool: features still in the model. alpha (k,): prior precision per feature
    (pruned ones keep the last value, >= the threshold). coef (k,): posterior mean, 0 where
    pruned. covariance (n_kept, n_kept): posterior covariance of the kept coefficients.
    noise_var: σ² (label units²). n_iter: iterations run.
    """

    keep: NDArray[np.bool_]
    alpha: NDArray[np.float64]
    coef: NDArray[np.float64]
    covariance: NDArray[np.float64]
    noise_var: float
    n_iter: int

    @property
    def indices(self) -> NDArray[np.intp]:
        """Indices of the kept features, ascending."""
        return np.flatnonzero(self.keep)


def _posterior(
    G: NDArray[np.float64],
    b: NDArray[np.float64],
    alpha: NDArray[np.float64],
    noise_prec: float,
    keep: NDArray[np.bool_],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Covariance (n_kept, n_kept) and mean (n_kept,) of the kept coefficients."""
    idx = np.flatnonzero(keep)
    lam = noise_prec * G[np.ix_(idx, idx)]
    lam[np.diag_indices_from(lam)] += alpha[idx]
    cov = scipy.linalg.cho_solve(scipy.linalg.cho_factor(lam, lower=True), np.eye(idx.size))
    return cov, noise_prec * (cov @ b[idx])


def ard(
    stats: SufficientStats,
    *,
    noise_var: float | None = None,
    update_noise: bool = True,
    max_iter: int = 300,
    tol: float = 1e-3,
    threshold_alpha: float = 1e4,
    alpha_shape: float = 1e-6,
    alpha_rate: float = 1e-6,
    noise_shape: float = 1e-6,
    noise_rate: float = 1e-6,
) -> ARDResult:
    """Re-estimate per-feature prior precisions and prune irrelevant features.

    Each iteration: V = (diag(α) + G/σ²)⁻¹ and β̂ = V b/σ² on the kept features;
    γ_k = 1 − α_k V_kk; α_k ← (γ_k + 2·alpha_shape) / (β̂_k² + 2·alpha_rate); if update_noise,
    1/σ² ← (n − Σγ + 2·noise_shape) / (|y − Xβ̂|² + 2·noise_rate) with the residual from the
    statistics; then features with α_k >= threshold_alpha are dropped. Stops when
    Σ|Δβ̂| < tol or nothing is left.

    noise_var: initial (or, with update_noise=False, fixed) σ²; default the label variance,
    as scikit-learn. Hyper-prior defaults and threshold_alpha equal scikit-learn's
    (alpha_1/2 ↔ noise_shape/rate, lambda_1/2 ↔ alpha_shape/rate, threshold_lambda).
    """
    k, n = stats.k, stats.n
    if n <= 0:
        raise ValueError("ARD needs learned examples; there are none")
    G, b = stats.G, stats.b
    if noise_var is None:
        label_var = max(stats.yy / n - (stats.sy / n) ** 2, 0.0)
        noise_prec = 1.0 / (label_var + np.finfo(np.float64).eps)
    elif noise_var > 0:
        noise_prec = 1.0 / float(noise_var)
    else:
        raise ValueError(f"noise_var must be > 0, got {noise_var}")
    alpha = np.ones(k)
    coef = np.zeros(k)
    keep = np.ones(k, dtype=bool)
    coef_old = None

    n_iter = 0
    while n_iter < max_iter:
        n_iter += 1
        cov, coef[keep] = _posterior(G, b, alpha, noise_prec, keep)
        sse = max(stats.yy - 2.0 * (b @ coef) + coef @ G @ coef, 0.0)
        gamma = 1.0 - alpha[keep] * np.diag(cov)
        alpha[keep] = (gamma + 2.0 * alpha_shape) / (coef[keep] ** 2 + 2.0 * alpha_rate)
        if update_noise:
            noise_prec = (n - gamma.sum() + 2.0 * noise_shape) / (sse + 2.0 * noise_rate)
        keep = alpha < threshold_alpha
        coef[~keep] = 0.0
        if coef_old is not None and np.abs(coef_old - coef).sum() < tol:
            break
        coef_old = coef.copy()
        if not keep.any():
            break

    if keep.any():
        cov, coef[keep] = _posterior(G, b, alpha, noise_prec, keep)
    else:
        cov = np.zeros((0, 0))
    return ARDResult(keep, alpha, coef, cov, float(1.0 / noise_prec), n_iter)
