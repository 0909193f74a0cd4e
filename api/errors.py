"""The one table mapping domain exceptions to HTTP status codes; bodies are {"detail": …}."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from mollsvc.errors import (
    IncompatibleFeatureSet,
    InvalidInput,
    InvalidParameters,
    InvalidSamples,
    LayerNotFound,
    MissionNotFound,
    MollsvcError,
    SceneExists,
    SceneNotFound,
    SnapshotNotFound,
    TilesError,
)

STATUS: dict[type[Exception], int] = {
    SceneNotFound: 404,
    MissionNotFound: 404,
    SnapshotNotFound: 404,
    LayerNotFound: 404,
    SceneExists: 409,
    IncompatibleFeatureSet: 409,
    InvalidInput: 422,
    InvalidSamples: 422,
    InvalidParameters: 422,
    # fallbacks for the rest of each family (handlers match the most specific class)
    TilesError: 422,
    MollsvcError: 422,
}


def register_error_handlers(app: FastAPI, extra: dict[type[Exception], int] | None = None) -> None:
    """Answer each domain exception with its status and {"detail": message}; never cache."""
    table = {**STATUS, **(extra or {})}
    for exc_type, status in table.items():

        async def handler(request: Request, exc: Exception, status: int = status) -> JSONResponse:
            return JSONResponse(
                {"detail": str(exc)}, status_code=status, headers={"Cache-Control": "no-store"}
            )

        app.add_exception_handler(exc_type, handler)
