"""Learner benchmarks: updates vs river, prediction with σ_p vs naive einsum, the median vs
the mean, ARD vs sklearn.

Run: .venv/bin/python benchmarks/bench_learning.py
Prints one table (case, ours, reference, ratio = how many times faster ours is), then the
correctness checks and how the references were run. BLAS is limited to THREADS threads for
both sides; every time is the best of a few repeats.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import numpy as np
from river.linear_model import BayesianLinearRegression
from sklearn.linear_model import ARDRegression
from threadpoolctl import threadpool_limits

from mollsvc.costs import LOG_COST_MAX, LOG_COST_MIN, LOG_COST_THRESHOLDS
from mollsvc.learning import BayesianLinearModel, SufficientStats, ard

THREADS = 2
ALPHA, SIGMA_L, SIGMA_G = 0.5, 0.3, 0.2  # prior precision, noise (ln cost)


def best_time(fn: Callable[[], object], repeat: int = 5) -> float:
    """Smallest wall time (s) of `repeat` calls."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def features(n: int, k: int, rng: np.random.Generator, dtype=np.float64) -> np.ndarray:
    """Feature rows like an overhead feature set: constant first, the rest in [-1, 1]."""
    X = rng.uniform(-1.0, 1.0, (n, k)).astype(dtype)
    X[:, 0] = 1
    return X


def bench_updates(rows: list, notes: list) -> None:
    n, k, n_river = 100_000, 20, 10_000
    rng = np.random.default_rng(1)
    X = features(n, k, rng)
    y = X @ rng.normal(0, 1, k) + rng.normal(0, 0.36, n)
    s2 = SIGMA_L**2 + SIGMA_G**2

    def ours_batched() -> None:
        model = BayesianLinearModel(k, alpha=ALPHA, sigma_l=SIGMA_L, sigma_g=SIGMA_G)
        model.learn(X, y).posterior()

    def ours_one_by_one() -> BayesianLinearModel:
        model = BayesianLinearModel(k, alpha=ALPHA, sigma_l=SIGMA_L, sigma_g=SIGMA_G)
        for i in range(n_river):
            model.learn(X[i], y[i])
        model.posterior()
        return model

    dicts = [dict(enumerate(row.tolist())) for row in X[:n_river]]
    labels = y[:n_river].tolist()

    def river() -> BayesianLinearRegression:
        # river's alpha is the prior precision, beta the noise precision; learn_one, because
        # learn_many mis-initialises the precision for alpha != 1.
        model = BayesianLinearRegression(alpha=ALPHA, beta=1.0 / s2)
        for x, t in zip(dicts, labels, strict=True):
            model.learn_one(x, t)
        model.predict_one(dicts[0])  # forces river's posterior mean
        return model

    t_batched = best_time(ours_batched, repeat=20)
    t_one = best_time(ours_one_by_one, repeat=3)
    t_river = best_time(river, repeat=3)
    t_river_full = t_river * n / n_river
    rows.append(
        (f"updates {n // 1000}k×{k}, batched learn + posterior", t_batched, t_river_full, "s")
    )
    rows.append((f"updates {n_river // 1000}k×{k}, one example per call", t_one, t_river, "s"))

    ours_model, river_model = ours_one_by_one(), river()
    mu = ours_model.predict(X[:200], return_std=False)
    mu_river = np.array([river_model.predict_one(d) for d in dicts[:200]])
    notes.append(
        f"river timed on {n_river:,} learn_one calls (dicts built beforehand), extrapolated "
        f"linearly to {n:,}; max |mean diff| vs ours on the same data: "
        f"{np.abs(mu - mu_river).max():.1e}"
    )


def bench_predict(rows: list, notes: list) -> None:
    n, k, n_ref = 10_000_000, 20, 200_000
    rng = np.random.default_rng(2)
    Xt = features(5000, k, rng)
    model = BayesianLinearModel(k, alpha=ALPHA, sigma_l=SIGMA_L, sigma_g=SIGMA_G)
    model.learn(Xt, Xt @ rng.normal(0, 1, k) + rng.normal(0, 0.36, 5000))
    V, beta = model.covariance(), model.posterior().mean
    for dtype in (np.float64, np.float32):
        X = features(n, k, rng, dtype)
        t_ours = best_time(lambda X=X: model.predict(X))
        Xr = X[:n_ref].astype(np.float64)
        Vd = V.astype(np.float64)

        def naive(Xr=Xr, Vd=Vd) -> np.ndarray:
            return np.sqrt(SIGMA_L**2 + np.einsum("ij,jk,ik->i", Xr, Vd, Xr))

        t_ref = best_time(naive, repeat=3)
        name = np.dtype(dtype).name
        rows.append(
            (f"predict μ+σ_p {n // 10**6}M×{k} {name}", n / t_ours, n_ref / t_ref, "cells/s")
        )
        mu, sd = model.predict(X[:n_ref])
        err_sd = np.abs(sd - naive()).max()
        err_mu = np.abs(mu - Xr @ beta).max()
        notes.append(f"predict {name}: max |σ_p diff| {err_sd:.1e}, max |μ diff| {err_mu:.1e}")
    notes.append(
        f"predict reference: np.einsum('ij,jk,ik->i', X, V, X) (σ_p only, no mean) on "
        f"{n_ref:,} rows; ours computes μ and σ_p"
    )


def bench_median(rows: list, notes: list) -> None:
    """Serving the median of the threshold regressions against serving the mean, the same
    model and features (float32, as the service's decoded path); learning with the
    thresholds against without."""
    n, k = 2_000_000, 20
    rng = np.random.default_rng(4)
    Xt = features(100_000, k, rng)
    yt = np.clip(Xt @ rng.normal(0, 1, k) + 5.0, LOG_COST_MIN, LOG_COST_MAX)
    kw = {"alpha": ALPHA, "sigma_l": SIGMA_L, "sigma_g": SIGMA_G}
    label_range = (LOG_COST_MIN, LOG_COST_MAX)

    def learn(thresholds) -> BayesianLinearModel:
        stats = SufficientStats.zeros(k, thresholds)
        point = "mean" if thresholds is None else "median"
        model = BayesianLinearModel(k, stats=stats, point=point, label_range=label_range, **kw)
        return model.learn(Xt, yt)

    t_learn_median = best_time(lambda: learn(LOG_COST_THRESHOLDS).posterior())
    t_learn_mean = best_time(lambda: learn(None).posterior())
    rows.append((f"learn + posterior 100k×{k}, 32 thresholds", t_learn_median, t_learn_mean, "s"))
    median, mean = learn(LOG_COST_THRESHOLDS), learn(None)
    X = features(n, k, rng, np.float32)
    t_median = best_time(lambda: median.predict(X), repeat=3)
    t_mean = best_time(lambda: mean.predict(X), repeat=3)
    rows.append(
        (f"predict median+σ_p {n // 10**6}M×{k} float32", n / t_median, n / t_mean, "cells/s")
    )
    notes.append(
        "median rows: the reference is the same model serving the mean (no thresholds); "
        f"{len(LOG_COST_THRESHOLDS)} thresholds, the ratio is what the median costs"
    )


def bench_ard(rows: list, notes: list) -> None:
    n, k, n_relevant = 100_000, 33, 14
    rng = np.random.default_rng(3)
    X = features(n, k, rng)
    X[:, 1:6] = 0.6 * X[:, 1:6] + 0.4 * X[:, 6:11]  # correlated, like colour and texture
    coef = np.zeros(k)
    coef[0] = 3.5
    relevant = rng.choice(np.arange(1, k), n_relevant - 1, replace=False)
    coef[relevant] = rng.choice([-1, 1], n_relevant - 1) * rng.uniform(0.1, 1.0, n_relevant - 1)
    y = X @ coef + rng.normal(0, 0.4, n)

    t_stats = best_time(lambda: SufficientStats.zeros(k).learn(X, y), repeat=20)
    stats = SufficientStats.zeros(k).learn(X, y)
    t_ard = best_time(lambda: ard(stats), repeat=20)
    reference = ARDRegression(fit_intercept=False)
    t_ref = best_time(lambda: reference.fit(X, y), repeat=3)
    ours = ard(stats)
    rows.append((f"ARD {n // 1000}k×{k} on sufficient statistics", t_ard, t_ref, "s"))
    rows.append((f"ARD {n // 1000}k×{k} incl. stats pass", t_stats + t_ard, t_ref, "s"))
    rows.append((f"stats pass {n // 1000}k×{k} (X.T @ X, X.T @ y)", t_stats, None, "s"))
    same = np.array_equal(ours.keep, reference.coef_ != 0)
    notes.append(
        f"ARD: kept {ours.keep.sum()}/{k} (sklearn {np.count_nonzero(reference.coef_)}, "
        f"same set: {same}), iterations {ours.n_iter} vs {reference.n_iter_}, "
        f"max |coef diff| {np.abs(ours.coef - reference.coef_).max():.1e}"
    )


def fmt(value: float | None, unit: str) -> str:
    if value is None:
        return "—"
    if unit == "cells/s":
        return f"{value / 1e6:.1f} M cells/s"
    return f"{value * 1e3:.2f} ms" if value < 1 else f"{value:.2f} s"


def speedup(ours: float, ref: float | None, unit: str) -> str:
    """How many times faster ours is: a rate ratio for cells/s, a time ratio otherwise."""
    if ref is None:
        return "—"
    ratio = ours / ref if unit == "cells/s" else ref / ours
    return f"{ratio:.0f}×" if ratio >= 10 else f"{ratio:.2f}×"


def main() -> None:
    rows: list = []
    notes: list = []
    load_before = os.getloadavg()[0]
    with threadpool_limits(limits=THREADS):
        bench_updates(rows, notes)
        bench_predict(rows, notes)
        bench_median(rows, notes)
        bench_ard(rows, notes)
    notes.append(
        f"1-min load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after "
        f"(on {os.cpu_count()} CPUs; other processes inflate every time above)"
    )
    header = ("case", "ours", "reference", "ratio")
    table = [
        (case, fmt(ours, unit), fmt(ref, unit), speedup(ours, ref, unit))
        for case, ours, ref, unit in rows
    ]
    widths = [max(len(r[i]) for r in [header, *table]) for i in range(4)]
    for r in [header, tuple("-" * w for w in widths), *table]:
        print("  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip())
    print(f"\nBLAS threads: {THREADS} (threadpoolctl, both sides); ratio: times faster")
    for note in notes:
        print(f"- {note}")


if __name__ == "__main__":
    main()
