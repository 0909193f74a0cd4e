"""Closed-form log evidence of Bayesian linear regression from sufficient statistics.

Model: y_i = βᵀx_i + ε_i, ε_i ~ N(0, s²), prior β ~ N(0, A⁻¹), A = diag(α). With the data
statistics G = Σ w xxᵀ, b = Σ w x y, yy = Σ w y², n = Σ w, precision Λ = A + G/s² and
η = b/s², the determinant lemma and Woodbury give

    log p(y) = -½ [ n log(2π s²) + log|Λ| - log|A| + (yy - s² ηᵀΛ⁻¹η) / s² ].

Weights follow the *copies* convention: weight w_i is w_i identical copies of example i (its
likelihood raised to the power w_i). For unit weights this is exactly log N(y | 0, s²I + XA⁻¹Xᵀ).
It differs from scaling the noise precision by w_i (ε_i ~ N(0, s²/w_i)) only in the
normaliser: the posterior is the same under both.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

_LOG_2PI = float(np.log(2.0 * np.pi))


def prior_precision(alpha: ArrayLike, k: int) -> NDArray[np.float64]:
    """The prior precision diagonal (k,) from an isotropic scalar or per-feature (k,) alpha.

    Raises ValueError unless every alpha is finite and > 0.
    """
    a = np.asarray(alpha, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(k, float(a))
    if a.shape != (k,):
        raise ValueError(f"alpha must be a scalar or shape ({k},), got shape {a.shape}")
    if not np.all(np.isfinite(a) & (a > 0)):
        raise ValueError("alpha (prior precision) must be finite and > 0")
    return a


def log_evidence(
    G: ArrayLike,
    b: ArrayLike,
    yy: ArrayLike,
    n: ArrayLike,
    alpha: ArrayLike,
    noise_var: float,
) -> NDArray[np.float64]:
    """log p(y_1..y_n) (nats) by Cholesky, batched over leading axes (e.g. one per shift).

    G (..., k, k), b (..., k), yy (...), n (...): data statistics; alpha scalar or (k,) prior
    precision; noise_var s² (label units²). Returns shape (...) float64.
    """
    G = np.asarray(G, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    k = G.shape[-1]
    a = prior_precision(alpha, k)
    s2 = float(noise_var)
    if not s2 > 0:
        raise ValueError(f"noise variance must be > 0, got {s2}")
    lam = G / s2
    lam[..., np.arange(k), np.arange(k)] += a
    chol = np.linalg.cholesky(lam)
    logdet_ratio = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(-1) - np.log(a).sum()
    # ηᵀΛ⁻¹η = |L⁻¹η|²; a general solve broadcasts over the batch, a triangular one does not.
    z = np.linalg.solve(chol, (b / s2)[..., None])[..., 0]
    fit = np.asarray(yy, dtype=np.float64) - s2 * np.einsum("...i,...i->...", z, z)
    n = np.asarray(n, dtype=np.float64)
    return -0.5 * (n * (_LOG_2PI + np.log(s2)) + logdet_ratio + fit / s2)


class EvidenceProfile:
    """log evidence as a function of the noise variance s², data and prior held fixed.

    One eigendecomposition of A^(-½) G A^(-½) = Q D Qᵀ (with c = Qᵀ A^(-½) b) makes each s²
    O(k):  log|Λ| - log|A| = Σ log(1 + d_j/s²),  s² ηᵀΛ⁻¹η = Σ c_j² / (s² + d_j).

    G (k, k), b (k,), yy, n: data statistics; alpha scalar or (k,) prior precision.
    """

    def __init__(self, G: ArrayLike, b: ArrayLike, yy: float, n: float, alpha: ArrayLike):
        G = np.asarray(G, dtype=np.float64)
        r = 1.0 / np.sqrt(prior_precision(alpha, G.shape[0]))
        d, q = np.linalg.eigh(G * r[:, None] * r[None, :])
        # G is positive semi-definite; rounding can push zero eigenvalues slightly negative.
        self._d = np.clip(d, 0.0, None)
        self._c2 = (q.T @ (np.asarray(b, dtype=np.float64) * r)) ** 2
        self._yy = float(yy)
        self._n = float(n)

    def __call__(self, noise_var: ArrayLike) -> NDArray[np.float64]:
        """log evidence (nats) for each s² in noise_var (any shape; same shape out)."""
        s2 = np.asarray(noise_var, dtype=np.float64)
        if not np.all(s2 > 0):
            raise ValueError("noise variances must be > 0")
        s2e = s2[..., None]
        logdet_ratio = np.log1p(self._d / s2e).sum(-1)
        fit = self._yy - (self._c2 / (s2e + self._d)).sum(-1)
        return -0.5 * (self._n * (_LOG_2PI + np.log(s2)) + logdet_ratio + fit / s2)
