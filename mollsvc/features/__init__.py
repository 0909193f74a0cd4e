"""The overhead feature stack: colour, texture, elevation, mixture memberships (pure arrays)."""

from mollsvc.features.featureset import FeatureParams, FeatureSet, ranges_from_samples
from mollsvc.features.mixture import MixtureModel
from mollsvc.features.stack import BlockInputs, feature_stack, raw_feature_names, raw_features

__all__ = [
    "BlockInputs",
    "FeatureParams",
    "FeatureSet",
    "MixtureModel",
    "feature_stack",
    "ranges_from_samples",
    "raw_feature_names",
    "raw_features",
]
