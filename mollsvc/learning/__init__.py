"""Online learners: scoped Bayesian linear regression, its evidence, and ARD (DESIGN.md §2)."""

from mollsvc.learning.ard import ARDResult, ard
from mollsvc.learning.blr import (
    POINT_ESTIMATES,
    BayesianLinearModel,
    GroupNoise,
    Posterior,
    SufficientStats,
    correlated_example_weight,
    fuse,
)
from mollsvc.learning.evidence import EvidenceProfile, log_evidence, prior_precision
from mollsvc.learning.expansion import LEARNERS, FeatureMap

__all__ = [
    "LEARNERS",
    "POINT_ESTIMATES",
    "ARDResult",
    "BayesianLinearModel",
    "EvidenceProfile",
    "FeatureMap",
    "GroupNoise",
    "Posterior",
    "SufficientStats",
    "ard",
    "correlated_example_weight",
    "fuse",
    "log_evidence",
    "prior_precision",
]
