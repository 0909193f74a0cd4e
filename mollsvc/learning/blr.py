"""Scoped Bayesian linear regression in information form (DESIGN.md §2).

Model y = βᵀx + ε with ε ~ N(0, σ_l²); labels carry perception noise σ_g², so training
uses s² = σ_l² + σ_g². Prior β ~ N(m, diag(α)⁻¹), with m = 0 (as first proposed) or a prior
prediction y0 on the constant weights. The data statistics (G, b, yy, n) are the source of
truth; the posterior Λ = diag(α) + G/s², β̂ = m + Λ⁻¹ (b − G m)/s² is derived from them by
Cholesky on demand. Learning adds to the statistics and unlearning subtracts from them; a
covariance is never downdated.

Units: x are feature values (rescaled to [-1, 1] by the feature set), y is ln cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Self

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from mollsvc.learning.evidence import EvidenceProfile, log_evidence, prior_precision
from mollsvc.learning.kernels import predict_stored_cells
from mollsvc.learning.median import median_from_cdf

Array = NDArray[np.float64]

POINT_ESTIMATES = ("mean", "median")
"""What a model serves as its prediction μ (`BayesianLinearModel(point=…)`)."""

DEFAULT_CHUNK_ROWS = 65536
"""Rows per block in `predict`: keeps temporaries at ~k·0.5 MB while BLAS stays efficient."""


def _two_sum(a: Array, b: Array) -> tuple[Array, Array]:
    """Knuth's error-free addition: s + e == a + b exactly, s = fl(a + b)."""
    s = a + b
    bv = s - a
    return s, (a - (s - bv)) + (b - bv)


@dataclass(eq=False)
class SufficientStats:
    """Weighted data statistics of a linear-Gaussian model, exactly reversible.

    G (k, k) = Σ w x xᵀ, b (k,) = Σ w x y, q (k,) = Σ w x y², yy = Σ w y², n = Σ w,
    sy = Σ w y (float64). q is the squared label's moment per feature: where feature j is
    the 0/1 indicator of a group of examples (an expert's constant), q_j is the group's own
    Σ w y², which a noise variance per group needs (`GroupNoise`). Statistics saved before q
    existed have q = NaN (unknown; rebuilding them from the ledger restores it).
    thresholds (T,), increasing label values (ln cost), and below (k, T) = Σ w x 1[y ≤ t]:
    the right-hand sides of regressions of the indicators 1[y ≤ t] on the same features,
    which share G — the label's distribution function at each threshold, from which a model
    serves a median (`BayesianLinearModel(point="median")`); T = 0 (the default) keeps none.
    Each is the high part (the float64 rounding) of a double-double accumulator whose low
    parts live in `compensation` (packed as G, b, q, below, yy, n, sy). Accumulation error is then
    ~1e-32 of the magnitudes added, so unlearning what was learned, in any order, restores
    the statistics to float64 rounding instead of leaving drift that grows with the number of
    updates and that the posterior amplifies once most of the data is gone.
    """

    G: Array
    b: Array
    yy: float = 0.0
    n: float = 0.0
    sy: float = 0.0
    compensation: Array | None = field(default=None, repr=False)
    q: Array | None = None
    thresholds: Array | None = None
    below: Array | None = None

    def __post_init__(self) -> None:
        self.G = np.array(self.G, dtype=np.float64)
        self.b = np.array(self.b, dtype=np.float64)
        k = self.b.shape[0] if self.b.ndim == 1 else -1
        if self.b.ndim != 1 or self.G.shape != (k, k):
            raise ValueError(f"need G (k, k) and b (k,), got {self.G.shape} and {self.b.shape}")
        self.q = np.zeros(k) if self.q is None else np.array(self.q, dtype=np.float64)
        if self.q.shape != (k,):
            raise ValueError(f"need q ({k},), got {self.q.shape}")
        thr = np.zeros(0) if self.thresholds is None else self.thresholds
        self.thresholds = np.array(thr, dtype=np.float64).reshape(-1)
        t = self.thresholds.size
        if not (np.isfinite(self.thresholds).all() and (np.diff(self.thresholds) > 0).all()):
            raise ValueError("thresholds must be finite and increasing")
        below = np.zeros((k, t)) if self.below is None else self.below
        self.below = np.array(below, dtype=np.float64)
        if self.below.shape != (k, t):
            raise ValueError(f"need below ({k}, {t}), got {self.below.shape}")
        self.yy, self.n, self.sy = float(self.yy), float(self.n), float(self.sy)
        size = k * k + 2 * k + k * t + 3
        if self.compensation is None:
            self.compensation = np.zeros(size)
        self.compensation = np.array(self.compensation, dtype=np.float64)
        if self.compensation.shape != (size,):
            raise ValueError(f"compensation must have shape ({size},)")
        # Incremented on every change, so a model can cache its posterior safely.
        self.version = 0

    @classmethod
    def zeros(cls, k: int, thresholds: ArrayLike | None = None) -> Self:
        """Statistics of no data for k features (and the indicators at `thresholds`)."""
        return cls(np.zeros((k, k)), np.zeros(k), thresholds=thresholds)

    @property
    def k(self) -> int:
        """Number of features."""
        return self.b.shape[0]

    def learn(self, X: ArrayLike, y: ArrayLike, w: ArrayLike | None = None) -> Self:
        """Add examples. X (m, k) or (k,), y (m,) or scalar (ln cost), w (m,) >= 0, default 1.

        Batch terms are formed in float64 (X.T @ X by BLAS; float32 features multiply
        exactly) and added to the compensated accumulator.
        """
        self._accumulate(self._batch_terms(X, y, w))
        return self

    def unlearn(self, X: ArrayLike, y: ArrayLike, w: ArrayLike | None = None) -> Self:
        """Subtract examples previously learned; same shapes as `learn`.

        Unlearning the same rows in the same batches as they were learned (e.g. one example
        at a time) cancels their terms exactly; a different batching agrees to the float64
        rounding of the batch products (~1e-16 of their size).
        """
        self._accumulate(-self._batch_terms(X, y, w))
        return self

    def __add__(self, other: SufficientStats) -> SufficientStats:
        """Statistics of the union of both data sets."""
        if other.k != self.k:
            raise ValueError(f"cannot add statistics of {other.k} features to {self.k}")
        if not np.array_equal(other.thresholds, self.thresholds):
            raise ValueError("cannot add statistics of indicators at other thresholds")
        out = self.copy()
        out._accumulate(other._packed(), other.compensation)
        return out

    def copy(self) -> SufficientStats:
        """An independent copy."""
        return SufficientStats(
            self.G,
            self.b,
            self.yy,
            self.n,
            self.sy,
            self.compensation,
            self.q,
            self.thresholds,
            self.below,
        )

    def scaled(self, weight: float) -> SufficientStats:
        """The statistics as if every example had been learned with `weight` times its
        weight (a new object; the compensation is scaled too, so it stays exact)."""
        w = float(weight)
        return SufficientStats(
            self.G * w,
            self.b * w,
            self.yy * w,
            self.n * w,
            self.sy * w,
            self.compensation * w,
            self.q * w,
            self.thresholds,
            self.below * w,
        )

    def shifted(self, y0: float, ones: ArrayLike) -> SufficientStats:
        """The statistics of the labels y − y0 (a new object, for inference; its compensation
        is folded into the values), for features of which those at indices `ones` sum to 1
        in every example (a constant; or every mixture component's constant, one of which is
        1), so that Σ w x = Σ_{j∈ones} G[:, j] and the shift is exact:
        b − y0·Σwx, q − 2·y0·b + y0²·Σwx, yy − 2·y0·sy + y0²·n, sy − y0·n. `below` stays
        that of the original labels at the original thresholds."""
        y0 = float(y0)
        G, b, q, below, (yy, n, sy) = self._unpack(self._packed() + self.compensation)
        sx = G[:, np.asarray(ones, np.int64)].sum(axis=1)
        return SufficientStats(
            G,
            b - y0 * sx,
            yy - 2 * y0 * sy + y0 * y0 * n,
            n,
            sy - y0 * n,
            q=q - 2 * y0 * b + y0 * y0 * sx,
            thresholds=self.thresholds,
            below=below,
        )

    def to_arrays(self) -> dict[str, Array]:
        """The exact state as a dict of float64 arrays (for np.savez, a database blob...)."""
        return {
            "G": self.G.copy(),
            "b": self.b.copy(),
            "q": self.q.copy(),
            "thresholds": self.thresholds.copy(),
            "below": self.below.copy(),
            "yy": np.float64(self.yy),
            "n": np.float64(self.n),
            "sy": np.float64(self.sy),
            "compensation": self.compensation.copy(),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, ArrayLike]) -> Self:
        """Inverse of `to_arrays`; extra keys are ignored. Arrays saved before q existed
        (no "q", a compensation without q's part) load with q = NaN: unknown; arrays saved
        before the indicators (no "below") load with none (T = 0)."""
        G, b = np.asarray(arrays["G"], np.float64), np.asarray(arrays["b"], np.float64)
        k = b.shape[0]
        comp = np.asarray(arrays["compensation"], np.float64)
        q = arrays.get("q")
        if q is None:
            q = np.full(k, np.nan)
            if comp.shape == (k * k + k + 3,):
                comp = np.concatenate([comp[: k * k + k], np.zeros(k), comp[k * k + k :]])
        return cls(
            G,
            b,
            float(arrays["yy"]),
            float(arrays["n"]),
            float(arrays["sy"]),
            comp,
            q,
            arrays.get("thresholds"),
            arrays.get("below"),
        )

    def _batch_terms(self, X: ArrayLike, y: ArrayLike, w: ArrayLike | None) -> Array:
        """Packed (G, b, q, below, yy, n, sy) terms of one batch, float64."""
        X = np.asarray(X, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if X.ndim == 1:
            X, y = X[None, :], y.reshape(1)
        m = X.shape[0]
        if X.ndim != 2 or X.shape[1] != self.k or y.shape != (m,):
            raise ValueError(f"need X (m, {self.k}) and y (m,), got X {X.shape} and y {y.shape}")
        t = self.thresholds.size
        below = (y[:, None] <= self.thresholds[None, :]).astype(np.float64) if t else None
        if w is None:
            gram = X.T @ X
            wy = y
            n = float(m)
        else:
            w = np.asarray(w, dtype=np.float64).reshape(-1)
            if w.shape != (m,) or not (np.isfinite(w).all() and (w >= 0).all()):
                raise ValueError(f"weights must be finite, >= 0 and of shape ({m},)")
            xs = X * np.sqrt(w)[:, None]
            gram = xs.T @ xs
            wy = w * y
            if t:
                below *= w[:, None]
            n = float(w.sum())
        # BLAS may not return an exactly symmetric product; Cholesky reads one triangle only.
        gram = 0.5 * (gram + gram.T)
        wyy = wy * y
        parts = [gram.ravel(), X.T @ wy, X.T @ wyy]
        if t:
            parts.append((X.T @ below).ravel())
        terms = np.concatenate([*parts, [wy @ y, n, wy.sum()]])
        # Any NaN or inf in X or y reaches diag(G) or yy, so checking the k² terms suffices.
        if not np.isfinite(terms).all():
            raise ValueError("features and labels must be finite (and their squares < 1e308)")
        return terms

    def _packed(self) -> Array:
        return np.concatenate(
            [self.G.ravel(), self.b, self.q, self.below.ravel(), [self.yy, self.n, self.sy]]
        )

    def _unpack(self, packed: Array) -> tuple[Array, Array, Array, Array, Array]:
        """G, b, q, below and (yy, n, sy) of a packed vector (views)."""
        k, t = self.k, self.thresholds.size
        b_end = k * k + k
        q_end = b_end + k
        below_end = q_end + k * t
        return (
            packed[: k * k].reshape(k, k),
            packed[k * k : b_end],
            packed[b_end:q_end],
            packed[q_end:below_end].reshape(k, t),
            packed[below_end:],
        )

    def _accumulate(self, terms: Array, terms_low: Array | None = None) -> None:
        """Add a packed double-double (terms + terms_low) to the accumulator."""
        hi, err = _two_sum(self._packed(), terms)
        err = err + self.compensation
        if terms_low is not None:
            err = err + terms_low
        hi, lo = _two_sum(hi, err)
        self.G, self.b, self.q, self.below, rest = self._unpack(hi)
        self.yy, self.n, self.sy = (float(v) for v in rest)
        self.compensation = lo
        self.version += 1


@dataclass(frozen=True)
class Posterior:
    """Gaussian posterior of β: mean (k,) and lower Cholesky factor `chol` (k, k) of Λ = L Lᵀ.

    row_noise (k,), optional: a row's model noise variance is σ_l² + xᵀ·row_noise (a
    `GroupNoise` puts each group's σ_l,g² at its indicator feature); None adds nothing.
    cdf (k, T) and cdf_grid (T + 2,), optional: the posterior means of the regressions of
    1[y ≤ t] at the interior points t of cdf_grid, whose ends are the label range; with
    them the point prediction μ is the median of that distribution
    (`mollsvc.learning.median`) instead of xᵀβ̂. σ_p stays the Gaussian model's.
    """

    mean: Array
    chol: Array
    row_noise: Array | None = None
    cdf: Array | None = None
    cdf_grid: Array | None = None

    def __post_init__(self) -> None:
        if (self.cdf is None) != (self.cdf_grid is None):
            raise ValueError("a posterior's cdf and cdf_grid come together")
        if self.cdf is not None:
            k, t = self.mean.shape[0], np.shape(self.cdf)[-1]
            if np.shape(self.cdf) != (k, t) or np.shape(self.cdf_grid) != (t + 2,):
                raise ValueError(f"need cdf ({k}, T) and cdf_grid (T + 2,)")

    def covariance(self) -> Array:
        """V = Λ⁻¹ (k, k)."""
        k = self.mean.shape[0]
        v = scipy.linalg.cho_solve((self.chol, True), np.eye(k))
        return 0.5 * (v + v.T)

    @cached_property
    def _weights(self) -> Array:
        """W = [L⁻ᵀ | β̂] (k, k+1): a row block X @ W holds (L⁻¹x)ᵀ in its first k columns and
        xᵀβ̂ in the next; with `row_noise`, a column gives the row's own noise variance; with
        `cdf`, its T columns follow. Computed once per posterior."""
        linv = scipy.linalg.solve_triangular(self.chol, np.eye(self.mean.shape[0]), lower=True)
        cols = [linv.T, self.mean[:, None]]
        if self.row_noise is not None:
            cols.append(self.row_noise[:, None])
        if self.cdf is not None:
            cols.append(self.cdf)
        return np.concatenate(cols, axis=1)

    def _point(self, r: NDArray, k: int) -> NDArray:
        """μ of a block of rows of X @ W (`_weights`): xᵀβ̂, or the median of the cdf."""
        if self.cdf is None:
            return r[:, k]
        return median_from_cdf(r[:, -self.cdf.shape[1] :], self.cdf_grid)

    def predict(
        self,
        X: ArrayLike,
        sigma_l: float,
        return_std: bool = True,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
    ) -> NDArray[np.floating] | tuple[NDArray[np.floating], NDArray[np.floating]]:
        """Predictive mean μ = xᵀβ̂ (with `cdf`: the median) and
        σ_p = sqrt(σ_l² + xᵀ·row_noise + xᵀVx) of ln cost.

        X (..., k), e.g. (N, k) or a (rows, cols, k) feature raster, float32 or float64;
        computed in that dtype (float32 carries ~1e-6 relative error), other dtypes as float64.
        Returns μ (...) and, if return_std, σ_p (...). Rows are processed in blocks of
        `chunk_rows`, each one GEMM X @ [L⁻ᵀ | β̂] giving L⁻¹x and μ together, with
        xᵀVx = |L⁻¹x|² (never negative).
        """
        X = np.asarray(X)
        if X.dtype not in (np.float32, np.float64):
            X = X.astype(np.float64)
        k = self.mean.shape[0]
        if X.shape[-1:] != (k,):
            raise ValueError(f"need features (..., {k}), got shape {X.shape}")
        lead = X.shape[:-1]
        flat = X.reshape(-1, k)
        dtype = X.dtype
        if not return_std and self.cdf is None:
            return (flat @ self.mean.astype(dtype)).reshape(lead)
        W = self._weights.astype(dtype)
        var_l = dtype.type(float(sigma_l) ** 2)
        N = flat.shape[0]
        mean = np.empty(N, dtype)
        std = np.empty(N, dtype)
        chunk_rows = max(1, int(chunk_rows))
        block = np.empty((min(chunk_rows, N), W.shape[1]), dtype)
        for start in range(0, N, chunk_rows):
            stop = min(start + chunk_rows, N)
            r = block[: stop - start]
            np.matmul(flat[start:stop], W, out=r)
            mean[start:stop] = self._point(r, k)
            if not return_std:
                continue
            z = r[:, :k]
            var = np.einsum("ij,ij->i", z, z)
            var += var_l
            if self.row_noise is not None:
                var += np.maximum(r[:, k + 1], 0)
            np.sqrt(var, out=std[start:stop])
        if not return_std:
            return mean.reshape(lead)
        return mean.reshape(lead), std.reshape(lead)

    def predict_stored(
        self,
        stored: ArrayLike,
        scale: ArrayLike,
        offset: ArrayLike,
        sigma_l: float,
        return_std: bool = True,
    ) -> NDArray[np.float32] | tuple[NDArray[np.float32], NDArray[np.float32]]:
        """`predict` on features as a raster stores them: band-major `stored` (k, ...) of any
        real dtype (a feature COG's int8 bands) decoding to x = stored·scale + offset, with
        scale and offset (k,) per band.

        The decode is folded into the weights, W' = diag(scale)·W and w₀ = offsetᵀ·W, so the
        features are neither rescaled nor transposed; one compiled call
        (`mollsvc.learning.kernels.predict_stored_cells`, GIL released) computes W'ᵀ @ stored
        in float32 and the norms. Returns μ (...) and, if return_std, σ_p (...), float32.
        """
        if self.row_noise is not None:
            raise ValueError("a posterior with noise per row predicts on decoded features only")
        stored = np.asarray(stored)
        k = self.mean.shape[0]
        if stored.shape[:1] != (k,):
            raise ValueError(f"need stored features (k={k}, ...), got shape {stored.shape}")
        lead = stored.shape[1:]
        flat = stored.reshape(k, -1)
        scale = np.asarray(scale, np.float64).reshape(k)
        offset = np.asarray(offset, np.float64).reshape(k)
        if self.cdf is not None and not return_std:
            return self._stored_median(flat, scale, offset).reshape(lead)
        W = self._weights[:, : k + 1] if return_std else self.mean[:, None]
        Wt = np.ascontiguousarray((W * scale[:, None]).T, np.float32)
        bias = (offset @ W).astype(np.float32)[:, None]
        N = flat.shape[1]
        mean = np.empty(N, np.float32)
        std = np.empty(N if return_std else 0, np.float32)
        predict_stored_cells(flat, Wt, bias.reshape(-1), float(sigma_l) ** 2, mean, std)
        if self.cdf is not None:  # the kernel's σ_p, the cdf's median in place of xᵀβ̂
            mean = self._stored_median(flat, scale, offset)
        if not return_std:
            return mean.reshape(lead)
        return mean.reshape(lead), std.reshape(lead)

    def _stored_median(
        self, flat: NDArray, scale: Array, offset: Array, chunk_rows: int = DEFAULT_CHUNK_ROWS
    ) -> NDArray[np.float32]:
        """The median (n,) float32 of band-major stored features `flat` (k, n), decoded by
        `scale` and `offset` folded into the cdf's weights."""
        W = (self.cdf * scale[:, None]).astype(np.float32)
        bias = (offset @ self.cdf).astype(np.float32)
        out = np.empty(flat.shape[1], np.float32)
        for start in range(0, flat.shape[1], chunk_rows):
            block = flat[:, start : start + chunk_rows].T.astype(np.float32) @ W
            out[start : start + chunk_rows] = median_from_cdf(block + bias, self.cdf_grid)
        return out


@dataclass(frozen=True, eq=False)
class GroupNoise:
    """A model noise σ_l of its own for each group of weights, in a model where every example
    has features in one group only (the experts learner: one linear model per mixture
    component), so the groups' regressions are independent and each has an exact evidence.

    members (k,): the group (0 … g-1) of each weight; indicators (g,): the weight whose
    feature is the group's 0/1 indicator (its constant), so the group's n and Σ y² are
    G[j, j] and q[j]. prior_n: how many examples the prior belief is worth — each group's
    σ_l maximises its evidence times a prior on s² = σ_l² + σ_g² whose mode is
    s0² = prior_sigma_l² + σ_g² (prior_sigma_l None: the model's shared σ_l), worth prior_n
    examples with that squared residual (log p(s²) = -½·prior_n·(log s² + s0²/s²)). A group
    with no examples keeps prior_sigma_l;
    a group whose labels spread more than its features explain gets a larger one, so its
    predictions are no longer confident.
    """

    members: NDArray[np.int64]
    indicators: NDArray[np.int64]
    prior_n: float = 20.0
    prior_sigma_l: float | None = None

    def __post_init__(self) -> None:
        members = np.asarray(self.members, np.int64).reshape(-1)
        indicators = np.asarray(self.indicators, np.int64).reshape(-1)
        g = indicators.size
        if g == 0 or members.min(initial=0) < 0 or members.max(initial=0) >= g:
            raise ValueError(f"members must be group numbers in [0, {g}) for {g} indicators")
        if not (indicators < members.size).all() or not (members[indicators] == np.arange(g)).all():
            raise ValueError("each group's indicator must be one of its own weights")
        if not (math.isfinite(self.prior_n) and self.prior_n >= 0):
            raise ValueError(f"prior_n must be finite and >= 0, got {self.prior_n}")
        if self.prior_sigma_l is not None and not (
            math.isfinite(self.prior_sigma_l) and self.prior_sigma_l >= 0
        ):
            raise ValueError(f"prior_sigma_l must be finite and >= 0, got {self.prior_sigma_l}")
        object.__setattr__(self, "members", members)
        object.__setattr__(self, "indicators", indicators)

    @cached_property
    def blocks(self) -> list[NDArray[np.int64]]:
        """The weights (indices) of each group."""
        return [np.flatnonzero(self.members == g) for g in range(self.indicators.size)]

    def sigma_l(
        self, stats: SufficientStats, alpha: Array, sigma_l: float, sigma_g: float
    ) -> Array | None:
        """σ_l per group (g,) for these statistics, prior precision alpha (k,) and the shared
        σ_l, σ_g; None when the statistics do not know q (saved before it existed)."""
        q = stats.q[self.indicators]
        if not np.isfinite(q).all():
            return None
        var_g = float(sigma_g) ** 2
        mode = float(sigma_l if self.prior_sigma_l is None else self.prior_sigma_l)
        s0 = mode**2 + var_g
        out = np.full(self.indicators.size, mode)
        for g, idx in enumerate(self.blocks):
            n = float(stats.G[self.indicators[g], self.indicators[g]])
            if n <= 0:
                continue
            profile = EvidenceProfile(stats.G[np.ix_(idx, idx)], stats.b[idx], q[g], n, alpha[idx])

            def objective(s2: Array, profile: EvidenceProfile = profile) -> Array:
                return profile(s2) - 0.5 * self.prior_n * (np.log(s2) + s0 / s2)

            out[g] = best_sigma_l(objective, var_g)
        return out

    def check_independent(self, G: Array) -> None:
        """Raise ValueError unless G has no product of features of two different groups."""
        cross = self.members[:, None] != self.members[None, :]
        if np.any(G[cross] != 0):
            raise ValueError("examples have features in more than one group")


def best_sigma_l(objective, var_g: float, candidates: ArrayLike | None = None) -> float:
    """The σ_l maximising objective(σ_l² + σ_g²) (a function of the noise variance s²,
    vectorised). candidates: σ_l values to choose from; default a log grid over [1e-3, 10]
    refined by bounded Brent search around the best grid point."""
    grid = np.geomspace(1e-3, 10.0, 121) if candidates is None else candidates
    grid = np.asarray(grid, dtype=np.float64).reshape(-1)
    if grid.size == 0 or not np.all(np.isfinite(grid) & (grid >= 0)):
        raise ValueError("sigma_l candidates must be finite and >= 0")
    i = int(np.argmax(objective(grid**2 + var_g)))
    best = float(grid[i])
    if candidates is None:
        lo, hi = np.log(grid[max(i - 1, 0)]), np.log(grid[min(i + 1, grid.size - 1)])
        res = scipy.optimize.minimize_scalar(
            lambda t: -float(objective(np.exp(2.0 * t) + var_g)),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-7},
        )
        if -res.fun >= objective(best**2 + var_g):
            best = float(np.exp(res.x))
    return best


def correlated_example_weight(cell_m: float, correlation_m: float) -> float:
    """What one example (one cell of `cell_m` metres) counts as when labels are correlated
    over `correlation_m` metres: the cells of one correlation_m × correlation_m square
    together count as one independent example, so (cell_m / correlation_m)², at most 1.
    correlation_m 0: every cell is independent (1)."""
    if not (math.isfinite(cell_m) and cell_m > 0):
        raise ValueError(f"cell size must be > 0 m, got {cell_m}")
    if not (math.isfinite(correlation_m) and correlation_m >= 0):
        raise ValueError(f"correlation length must be finite and >= 0 m, got {correlation_m}")
    if correlation_m <= cell_m:
        return 1.0
    return (cell_m / correlation_m) ** 2


class BayesianLinearModel:
    """Bayesian linear map from features to ln cost, learned and unlearned online.

    alpha: prior precision of β, a scalar (isotropic) or (k,) per feature (1/ln-cost²).
    sigma_l: model noise σ_l (ln cost), the spread of true log cost around βᵀx.
    sigma_g: perception label noise σ_g (ln cost). Training noise is s² = σ_l² + σ_g².
    stats: the data statistics (default: no data). Learning into them directly, replacing
    them or changing a hyperparameter all invalidate the cached posterior.
    group_noise: a σ_l per group of weights (`GroupNoise`), each fitted to its group's data
    with the shared sigma_l as its prior mode; None: sigma_l everywhere.
    example_weight: what one learned example counts as, in (0, 1]. Labels of neighbouring
    cells are correlated, so n of them carry the information of fewer independent ones
    (`correlated_example_weight`); the posterior, the evidence, ML-II and the σ_l per group
    see the statistics times this weight (`data`), as if every example had been learned
    with it. `stats` stay what was learned.
    prior_mean: the ln cost the model predicts before any example (y0): the prior mean of
    the `constant_weights` (indices of weights whose features sum to 1 in every example —
    the constant, or each mixture component's constant in the experts model), the other
    weights' being 0; so every cell's prior prediction is y0, and the model is the
    zero-mean one on labels y − y0 (`data`). 0: the prior N(0, diag(α)⁻¹) as first proposed,
    whose untrained map predicts ln cost 0 (below the cost range) everywhere.
    point: what `predict` serves as μ — "mean" (xᵀβ̂, as first proposed) or "median": the
    median of the label distribution given by the regressions of 1[y ≤ t] at the
    statistics' thresholds, with the same prior precision, noise and Gram matrix (one more
    right-hand side each; their prior is the step 1[y0 ≤ t] on the constant weights, so an
    untrained map serves y0 as the mean does), within `label_range` (lo, hi) — the range
    every label lies in, beyond the first and last thresholds. Where labels sit at a few
    levels (a roof, a canopy) the mean falls between them and the median picks one.
    Statistics without thresholds (saved before they existed) serve the mean
    (`serves_median`).
    """

    def __init__(
        self,
        n_features: int,
        *,
        alpha: float | ArrayLike = 1.0,
        sigma_l: float = 0.5,
        sigma_g: float = 0.25,
        stats: SufficientStats | None = None,
        group_noise: GroupNoise | None = None,
        example_weight: float = 1.0,
        prior_mean: float = 0.0,
        constant_weights: ArrayLike | None = None,
        point: str = "mean",
        label_range: tuple[float, float] | None = None,
    ):
        if point not in POINT_ESTIMATES:
            raise ValueError(f"point must be one of {POINT_ESTIMATES}, got {point!r}")
        self.point = point
        self.label_range = None if label_range is None else tuple(map(float, label_range))
        if point == "median" and self.label_range is None:
            raise ValueError("a median needs the label_range every label lies in")
        if not (math.isfinite(example_weight) and 0 < example_weight <= 1):
            raise ValueError(f"example_weight must be in (0, 1], got {example_weight}")
        self.example_weight = float(example_weight)
        if not math.isfinite(prior_mean):
            raise ValueError(f"prior_mean must be finite, got {prior_mean}")
        ones = np.zeros(0, np.int64) if constant_weights is None else constant_weights
        self._constant_weights = np.unique(np.asarray(ones, np.int64).reshape(-1))
        if prior_mean != 0 and not self._constant_weights.size:
            raise ValueError("a prior_mean needs the constant_weights it sits on")
        if self._constant_weights.size and not (
            self._constant_weights[0] >= 0 and self._constant_weights[-1] < n_features
        ):
            raise ValueError(f"constant_weights must be indices of the {n_features} weights")
        self._prior_mean = float(prior_mean)
        self.alpha = alpha
        self.sigma_l = sigma_l
        self.sigma_g = sigma_g
        self.stats = SufficientStats.zeros(n_features) if stats is None else stats
        if self.stats.k != n_features:
            raise ValueError(f"stats have {self.stats.k} features, model {n_features}")
        if group_noise is not None and group_noise.members.size != n_features:
            raise ValueError(
                f"group noise covers {group_noise.members.size} weights, model {n_features}"
            )
        self.group_noise = group_noise
        thr = self.stats.thresholds
        if (
            self.label_range is not None
            and thr.size
            and not (self.label_range[0] < thr[0] and thr[-1] < self.label_range[1])
        ):
            raise ValueError(f"label_range {self.label_range} must enclose the thresholds")
        if not (sigma_l >= 0 and sigma_g >= 0 and self.noise_var > 0):
            raise ValueError(f"need sigma_l, sigma_g >= 0, not both 0; got {sigma_l}, {sigma_g}")
        self.prior_precision()  # validates alpha
        self._cache: tuple[tuple, Posterior] | None = None
        # σ_l per group, fitted once per state of the statistics (posterior, evidence, summary)
        self._sigma_cache: tuple[SufficientStats, tuple, Array | None] | None = None
        self._data_cache: tuple[SufficientStats, tuple, SufficientStats] | None = None

    @property
    def prior_mean(self) -> float:
        """y0, the prior prediction of every cell (ln cost); fixed for the model's life."""
        return self._prior_mean

    @property
    def serves_median(self) -> bool:
        """Whether `predict` serves the median: asked for, and the statistics have thresholds."""
        return self.point == "median" and self.stats.thresholds.size > 0

    @property
    def constant_weights(self) -> NDArray[np.int64]:
        """Indices of the weights whose prior mean is `prior_mean`."""
        return self._constant_weights.copy()

    def prior_mean_vector(self) -> Array:
        """m (k,): the prior mean of β."""
        m = np.zeros(self.n_features)
        m[self._constant_weights] = self._prior_mean
        return m

    @property
    def data(self) -> SufficientStats:
        """The statistics the model infers from: `stats` times `example_weight`, of the
        labels less `prior_mean` (the same object when neither applies; else a copy cached
        per state of the statistics)."""
        if self.example_weight == 1.0 and self._prior_mean == 0.0:
            return self.stats
        key = (self.stats.version, self.example_weight)
        cached = self._data_cache
        if cached is not None and cached[0] is self.stats and cached[1] == key:
            return cached[2]
        data = self.stats
        if self.example_weight != 1.0:
            data = data.scaled(self.example_weight)
        if self._prior_mean != 0.0:
            data = data.shifted(self._prior_mean, self._constant_weights)
        self._data_cache = (self.stats, key, data)
        return data

    @property
    def n_features(self) -> int:
        """k, the number of features (a constant feature included if the caller adds one)."""
        return self.stats.k

    @property
    def noise_var(self) -> float:
        """Training noise s² = σ_l² + σ_g² (ln cost²)."""
        return float(self.sigma_l) ** 2 + float(self.sigma_g) ** 2

    def prior_precision(self) -> Array:
        """diag(A), the prior precision per feature (k,)."""
        return prior_precision(self.alpha, self.n_features)

    def learn(self, X: ArrayLike, y: ArrayLike, w: ArrayLike | None = None) -> Self:
        """Learn examples: X (m, k) or (k,) features, y (m,) ln cost, w (m,) weights >= 0."""
        self.stats.learn(X, y, w)
        return self

    def unlearn(self, X: ArrayLike, y: ArrayLike, w: ArrayLike | None = None) -> Self:
        """Unlearn previously learned examples (exact subtraction); shapes as `learn`."""
        self.stats.unlearn(X, y, w)
        return self

    def posterior(self) -> Posterior:
        """β̂ (k,) and the Cholesky factor of Λ = diag(α) + G/s², cached until anything changes.

        Raises ValueError if Λ is not positive definite, which only happens when examples
        were unlearned that had never been learned.
        """
        a = self.prior_precision()
        s2 = self.noise_var
        if not s2 > 0:
            raise ValueError("sigma_l² + sigma_g² must be > 0")
        key = (
            self.stats,
            self.stats.version,
            self.example_weight,
            a.tobytes(),
            s2,
            self.sigma_l,
            self.group_noise,
            self.serves_median,
        )
        cached = self._cache
        if cached is not None and cached[0][0] is key[0] and cached[0][1:] == key[1:]:
            return cached[1]
        s2w, row_noise = self._weight_noise(a)
        r = 1.0 / np.sqrt(s2w)
        data = self.data
        if row_noise is not None:
            self.group_noise.check_independent(data.G)
        lam = data.G * r[:, None] * r[None, :]
        lam[np.diag_indices_from(lam)] += a
        try:
            chol = np.linalg.cholesky(lam)
        except np.linalg.LinAlgError as exc:
            raise ValueError(
                "posterior precision is not positive definite: were examples unlearned "
                "that had not been learned?"
            ) from exc
        mean = scipy.linalg.cho_solve((chol, True), data.b / s2w)
        cdf, grid = self._cdf(chol, s2w) if self.serves_median else (None, None)
        post = Posterior(self.prior_mean_vector() + mean, chol, row_noise, cdf, grid)
        self._cache = (key, post)
        return post

    def _cdf(self, chol: Array, s2w: Array) -> tuple[Array, Array]:
        """Posterior means (k, T) of the regressions of 1[y ≤ t], sharing Λ = L Lᵀ: with the
        prior mean m_t (the prior step c_t = 1[y0 ≤ t] on the constant weights),
        m_t + Λ⁻¹ (below_t − G m_t) / s²; and the grid (lo, thresholds…, hi)."""
        data, ones = self.data, self._constant_weights
        thr = self.stats.thresholds
        step = (self._prior_mean <= thr).astype(np.float64)
        sx = data.G[:, ones].sum(axis=1)
        rhs = data.below - sx[:, None] * step[None, :]
        cdf = scipy.linalg.cho_solve((chol, True), rhs / s2w[:, None])
        cdf[ones, :] += step[None, :]
        lo, hi = self.label_range
        return cdf, np.concatenate([[lo], thr, [hi]])

    def group_sigma_l(self) -> Array | None:
        """σ_l of each group (g,) as fitted to the statistics; None without group noise or
        when the statistics predate q (then sigma_l applies everywhere)."""
        if self.group_noise is None:
            return None
        a = self.prior_precision()
        key = (
            self.stats.version,
            self.example_weight,
            a.tobytes(),
            self.sigma_l,
            self.sigma_g,
            self.group_noise,
        )
        cached = self._sigma_cache
        if cached is not None and cached[0] is self.stats and cached[1] == key:
            return cached[2]
        sig = self.group_noise.sigma_l(self.data, a, self.sigma_l, self.sigma_g)
        self._sigma_cache = (self.stats, key, sig)
        return sig

    def _weight_noise(self, a: Array) -> tuple[Array, Array | None]:
        """Training noise s² per weight (k,) and the posterior's row noise (k,) or None."""
        k = self.n_features
        sig = self.group_sigma_l()
        if sig is None:
            return np.full(k, self.noise_var), None
        var_l = sig**2
        row_noise = np.zeros(k)
        row_noise[self.group_noise.indicators] = var_l
        return var_l[self.group_noise.members] + float(self.sigma_g) ** 2, row_noise

    def covariance(self) -> Array:
        """Posterior covariance V = Λ⁻¹ of β (k, k)."""
        return self.posterior().covariance()

    def predict(
        self,
        X: ArrayLike,
        return_std: bool = True,
        chunk_rows: int = DEFAULT_CHUNK_ROWS,
    ) -> NDArray[np.floating] | tuple[NDArray[np.floating], NDArray[np.floating]]:
        """Predictive mean μ = xᵀβ̂ and σ_p = sqrt(σ_l² + xᵀVx) of ln cost (σ_l of the row's
        group with group noise); see `Posterior.predict` (X (..., k) float32 or float64)."""
        k = self.n_features
        if np.shape(X)[-1:] != (k,):
            raise ValueError(f"need features (..., {k}), got shape {np.shape(X)}")
        post = self.posterior()
        sigma_l = self.sigma_l if post.row_noise is None else 0.0
        return post.predict(X, sigma_l, return_std, chunk_rows)

    def predict_stored(
        self, stored: ArrayLike, scale: ArrayLike, offset: ArrayLike, return_std: bool = True
    ) -> NDArray[np.float32] | tuple[NDArray[np.float32], NDArray[np.float32]]:
        """μ and σ_p of ln cost on stored band-major features; see `Posterior.predict_stored`."""
        return self.posterior().predict_stored(stored, scale, offset, self.sigma_l, return_std)

    def log_evidence(self) -> float:
        """log p(y_1..y_n) (nats) of the learned labels under the prior and noise s².

        Weights count as copies of an example (see `mollsvc.learning.evidence`), and so does
        `example_weight`: this is the evidence of `data`. With a `prior_mean` it is the
        evidence of the labels less it, the same density (every prior prediction is y0).
        """
        st = self.data
        a = self.prior_precision()
        sig = self.group_sigma_l()
        if sig is None:
            return float(log_evidence(st.G, st.b, st.yy, st.n, a, self.noise_var))
        gn = self.group_noise
        var_g = float(self.sigma_g) ** 2
        total = 0.0
        for g, idx in enumerate(gn.blocks):
            j = gn.indicators[g]
            G = st.G[np.ix_(idx, idx)]
            total += float(
                log_evidence(G, st.b[idx], st.q[j], st.G[j, j], a[idx], sig[g] ** 2 + var_g)
            )
        return total

    def ml2_sigma_l(self, candidates: ArrayLike | None = None) -> float:
        """Set σ_l to the value maximising the evidence (ML-II), σ_g and α held fixed.

        candidates: σ_l values (ln cost) to choose from. Default: a log grid over
        [1e-3, 10] refined by bounded Brent search around the best grid point. Each candidate
        costs O(k) after one eigendecomposition. Returns the chosen σ_l (for `data`).
        """
        st = self.data
        if st.n <= 0:
            raise ValueError("ML-II needs learned examples; there are none")
        profile = EvidenceProfile(st.G, st.b, st.yy, st.n, self.prior_precision())
        self.sigma_l = best_sigma_l(profile, float(self.sigma_g) ** 2, candidates)
        return self.sigma_l

    def to_arrays(self) -> dict[str, Array]:
        """Hyperparameters and statistics as a dict of float64 arrays (exact round trip)."""
        return {
            "alpha": np.array(self.alpha, dtype=np.float64),
            "sigma_l": np.float64(self.sigma_l),
            "sigma_g": np.float64(self.sigma_g),
            "example_weight": np.float64(self.example_weight),
            "prior_mean": np.float64(self._prior_mean),
            "constant_weights": self._constant_weights.astype(np.float64),
            "point": np.float64(POINT_ESTIMATES.index(self.point)),
            "label_range": np.array(self.label_range or [], np.float64),
            **self.stats.to_arrays(),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, ArrayLike]) -> Self:
        """Inverse of `to_arrays`."""
        stats = SufficientStats.from_arrays(arrays)
        alpha = np.asarray(arrays["alpha"], dtype=np.float64)
        label_range = np.asarray(arrays.get("label_range", []), np.float64)
        return cls(
            stats.k,
            alpha=float(alpha) if alpha.ndim == 0 else alpha,
            sigma_l=float(arrays["sigma_l"]),
            sigma_g=float(arrays["sigma_g"]),
            stats=stats,
            example_weight=float(arrays.get("example_weight", 1.0)),
            prior_mean=float(arrays.get("prior_mean", 0.0)),
            constant_weights=np.asarray(arrays.get("constant_weights", []), np.int64),
            point=POINT_ESTIMATES[int(arrays.get("point", 0))],
            label_range=tuple(label_range) if label_range.size else None,
        )


def fuse(
    mu: ArrayLike, var_p: ArrayLike, y_direct: ArrayLike, var_direct: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Precision-weighted product of N(mu, var_p) and N(y_direct, var_direct), elementwise.

    All arguments broadcast (ln cost, ln cost²). Returns the fused mean and variance
    1/(1/var_p + 1/var_direct). Where var_direct is inf there is no direct estimate: the
    prediction passes through and y_direct (e.g. NaN) is ignored.
    """
    mu, var_p = np.asarray(mu, dtype=np.float64), np.asarray(var_p, dtype=np.float64)
    y_direct = np.asarray(y_direct, dtype=np.float64)
    prec_d = 1.0 / np.asarray(var_direct, dtype=np.float64)
    prec_p = 1.0 / var_p
    var = 1.0 / (prec_p + prec_d)
    direct = np.where(prec_d > 0, y_direct * prec_d, 0.0)
    return var * (mu * prec_p + direct), var
