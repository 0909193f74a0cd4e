"""Domain errors of the service layer; the API maps them to HTTP status codes in one table.

Messages say what was wrong and what is accepted.
"""

from tiles.errors import InvalidInput, LayerNotFound, SceneExists, SceneNotFound, TilesError


class MollsvcError(Exception):
    """Base class of domain errors."""


class MissionNotFound(MollsvcError):
    """No mission with that id."""


class SnapshotNotFound(MollsvcError):
    """No snapshot with that id."""


class InvalidSamples(MollsvcError):
    """A sample batch cannot be used as a whole (wrong shape, unknown CRS, too large)."""


class InvalidParameters(MollsvcError):
    """Hyperparameters or request parameters out of their accepted range."""


class IncompatibleFeatureSet(MollsvcError):
    """A model or snapshot applied to a scene with a different feature set."""


__all__ = [
    "IncompatibleFeatureSet",
    "InvalidInput",
    "InvalidParameters",
    "InvalidSamples",
    "LayerNotFound",
    "MissionNotFound",
    "MollsvcError",
    "SceneExists",
    "SceneNotFound",
    "SnapshotNotFound",
    "TilesError",
]
