"""Errors raised by the raster store; messages say what was wrong and what is accepted."""


class TilesError(Exception):
    """Base class of raster-store errors."""


class InvalidInput(TilesError):
    """An input raster cannot be used (unreadable, no CRS, zero size, no overlap)."""


class SceneNotFound(TilesError):
    """No scene of that name in the data directory."""


class SceneExists(TilesError):
    """A scene of that name already exists."""


class LayerNotFound(TilesError):
    """The scene has no layer of that name."""
