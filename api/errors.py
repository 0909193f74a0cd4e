"""The one table mapping domain exceptions to HTTP status codes; bodies are {"detail": …}."""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel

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


class ErrorOut(BaseModel):
    """Every error answer: what was wrong and what is accepted."""

    detail: str


ERROR_RESPONSES: dict[int | str, dict] = {
    status: {"model": ErrorOut, "description": text}
    for status, text in {
        401: "missing or unknown bearer token",
        403: "the token's role may not do this",
        404: "no such scene, mission, job, layer or tile",
        409: "conflicts with what exists",
        413: "request body too large",
        415: "unsupported content type",
        422: "invalid input",
    }.items()
}


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """FastAPI's own validation errors, as one message like every other error."""
    parts = []
    for error in exc.errors():
        where = ".".join(str(p) for p in error.get("loc", ()))
        parts.append(f"{where}: {error.get('msg')}" if where else str(error.get("msg")))
    return JSONResponse(
        {"detail": "invalid request: " + "; ".join(parts)},
        status_code=422,
        headers={"Cache-Control": "no-store"},
    )


def register_error_handlers(app: FastAPI, extra: dict[type[Exception], int] | None = None) -> None:
    """Answer each domain exception with its status and {"detail": message}; never cache."""
    app.add_exception_handler(RequestValidationError, _validation_error)
    table = {**STATUS, **(extra or {})}
    for exc_type, status in table.items():

        async def handler(request: Request, exc: Exception, status: int = status) -> JSONResponse:
            return JSONResponse(
                {"detail": str(exc)}, status_code=status, headers={"Cache-Control": "no-store"}
            )

        app.add_exception_handler(exc_type, handler)
