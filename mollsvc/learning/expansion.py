"""What a mission's weights multiply: the feature-set bands it uses, as they are or expanded
into per-cluster experts (pure arrays).

- "seed": the model is linear in the selected bands (the method as first proposed).
- "experts": every selected band times the one-hot indicator of the mixture component
  whose membership band (`gmm_*`) is largest at that cell — one linear model per
  component, still one exact Bayesian linear regression (k·c weights, c components), so
  learning, unlearning, evidence and the posterior stay closed-form.
- "pooled": the bands as they are *and* their experts — each component's model is a shared
  linear model plus the component's own deviation (both with the isotropic prior), so a
  component the vehicle has not met yet predicts with the shared model instead of the
  prior mean. One exact regression on k + k·c weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from mollsvc.features.featureset import CONSTANT_BAND, MEMBERSHIP_PREFIX

LEARNERS = ("seed", "experts", "pooled")


@dataclass(frozen=True)
class FeatureMap:
    """stack_names: the band names of the feature stack; used: the names the model uses
    (None: all, in stack order); learner: one of LEARNERS."""

    stack_names: tuple[str, ...]
    used: tuple[str, ...] | None = None
    learner: str = "seed"

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS}, got {self.learner!r}")
        if self.learner != "seed" and not len(self.clusters):
            raise ValueError(
                f"the {self.learner} learner needs mixture membership bands ({MEMBERSHIP_PREFIX}*) "
                "among the features used"
            )

    @cached_property
    def bands(self) -> NDArray[np.int64]:
        """Indices (k,) of the used bands in the stack."""
        if self.used is None:
            return np.arange(len(self.stack_names))
        return np.array([self.stack_names.index(n) for n in self.used], np.int64)

    @property
    def names(self) -> tuple[str, ...]:
        """Names (k,) of the used bands."""
        return tuple(self.stack_names[i] for i in self.bands)

    @cached_property
    def clusters(self) -> NDArray[np.int64]:
        """Columns (c,) of the used bands that are mixture memberships."""
        return np.array(
            [i for i, n in enumerate(self.names) if n.startswith(MEMBERSHIP_PREFIX)], np.int64
        )

    @property
    def dim(self) -> int:
        """Number of weights."""
        k, c = len(self.bands), len(self.clusters)
        return {"seed": k, "experts": k * c, "pooled": k + k * c}[self.learner]

    @property
    def weight_names(self) -> list[str]:
        """One name per weight: the band, and for experts "band@component"."""
        if self.learner == "seed":
            return list(self.names)
        parts = [self.names[j] for j in self.clusters]
        experts = [f"{n}@{p}" for n in self.names for p in parts]
        return experts if self.learner == "experts" else list(self.names) + experts

    def noise_groups(self) -> tuple[NDArray[np.int64], NDArray[np.int64]] | None:
        """For the experts learner with the constant band among the used ones: each weight's
        component (k·c,) and the weight of each component's constant (c,) — the groups of a
        noise per component (`mollsvc.learning.blr.GroupNoise`). None otherwise (the seed
        and pooled learners, whose examples are not split by component)."""
        if self.learner != "experts" or CONSTANT_BAND not in self.names:
            return None
        c = len(self.clusters)
        members = np.tile(np.arange(c, dtype=np.int64), len(self.bands))
        return members, self.constant_weights()

    def constant_weights(self) -> NDArray[np.int64]:
        """The weights multiplying the constant band, whose features sum to 1 in every
        example — seed: the constant; experts: each component's constant; pooled: the shared
        constant (the components' deviations from it stay centred on 0). Empty when the
        constant band is not used. A prior prediction sits on these
        (`BayesianLinearModel(prior_mean=…)`)."""
        if CONSTANT_BAND not in self.names:
            return np.zeros(0, np.int64)
        j = self.names.index(CONSTANT_BAND)
        if self.learner == "experts":
            c = len(self.clusters)
            return j * c + np.arange(c, dtype=np.int64)
        return np.array([j], np.int64)

    def __call__(self, stack_rows: NDArray) -> NDArray:
        """Stack rows (m, K) (every band of the stack) → what the weights multiply
        (m, dim), in the input's float dtype."""
        X = np.asarray(stack_rows)[:, self.bands]
        if self.learner == "seed":
            return X
        c = len(self.clusters)
        winner = np.argmax(X[:, self.clusters], axis=1)
        out = np.zeros((len(X), X.shape[1], c), X.dtype)
        out[np.arange(len(X)), :, winner] = X
        experts = out.reshape(len(X), -1)
        return experts if self.learner == "experts" else np.hstack([X, experts])
