"""Model versions: list, train, activate, roll back, delete, report."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Request, Response
from starlette.concurrency import run_in_threadpool

from service import wire
from service.api.auth import require_api_key
from service.api.body import parse_model
from service.api.deps import get_engine, json_response
from service.api.openapi import API_KEY, STORE_UNAVAILABLE, body_of
from service.engine import Engine

router = APIRouter(prefix="/models", tags=["models"])

EngineDep = Annotated[Engine, Depends(get_engine)]
#: SQLite INTEGER is 64-bit signed; a larger path number must be a 422, not an OverflowError (500)
MAX_VERSION = 2**63 - 1
Version = Annotated[int, Path(ge=1, le=MAX_VERSION, description="model version")]
_AUTH = [Depends(require_api_key)]


@router.get(
    "", response_model=wire.ModelList, responses=STORE_UNAVAILABLE, summary="All model versions and the active one"
)
def list_models(engine: EngineDep) -> Response:
    """Every stored version, oldest first."""
    return json_response(engine.list_models())


@router.post(
    "/train",
    response_model=wire.TrainAnswer,
    dependencies=_AUTH,
    openapi_extra=body_of(wire.TrainRequest, required=False),
    responses={
        **API_KEY,
        **STORE_UNAVAILABLE,
        409: {"description": "no labelled observations stored yet"},
        422: {"description": "invalid body, with the field at fault"},
    },
    summary="Train every part the stored data allows; activates it unless activate=false",
)
async def train(request: Request, engine: EngineDep) -> Response:
    """Train a new version from the store (``{}`` or an empty body: train and activate)."""
    req = parse_model(await request.body(), wire.TrainRequest, empty_ok=True)
    return json_response(await run_in_threadpool(engine.train, req))


@router.post(
    "/rollback",
    response_model=wire.ModelInfo,
    dependencies=_AUTH,
    responses={**API_KEY, **STORE_UNAVAILABLE, 409: {"description": "no earlier active version"}},
    summary="Re-activate the version that was active before the current one",
)
def rollback(engine: EngineDep) -> Response:
    """Roll back to the previously active version."""
    return json_response(engine.rollback())


@router.post(
    "/{version}/activate",
    response_model=wire.ModelInfo,
    dependencies=_AUTH,
    responses={**API_KEY, **STORE_UNAVAILABLE, 404: {"description": "no such version"}},
    summary="Make a stored version the active model",
)
def activate(version: Version, engine: EngineDep) -> Response:
    """Activate ``version`` (its statistics plus every labelled observation stored after it)."""
    return json_response(engine.activate(version))


@router.delete(
    "/{version}",
    status_code=204,
    dependencies=_AUTH,
    responses={
        **API_KEY,
        **STORE_UNAVAILABLE,
        404: {"description": "no such version"},
        409: {"description": "the version is active"},
    },
    summary="Delete a stored version (not the active one)",
)
def delete(version: Version, engine: EngineDep) -> Response:
    """Delete ``version``."""
    engine.delete_model(version)
    return Response(status_code=204)


@router.get(
    "/{version}/report",
    responses={**STORE_UNAVAILABLE, 404: {"description": "no such version"}},
    summary="Held-out accuracy per measure, confusion matrices, counts per cell",
)
def report(version: Version, engine: EngineDep) -> dict[str, Any]:
    """The training report of ``version``: ``accuracy`` and ``confusion`` (rows = true cell) per measure, ``counts``."""
    return engine.report(version)


@router.get(
    "/{version}/som",
    response_model=wire.SomInfo,
    responses={**STORE_UNAVAILABLE, 404: {"description": "no such version, or the version has no SOM part"}},
    summary="The version's geodesic SOM: grid, per-neuron observation counts, centroids and cells",
)
def som(version: Version, engine: EngineDep) -> Response:
    """Neuron count, grid shape, training observations per neuron, and each neuron's surveyed centroid and cell."""
    return json_response(engine.som_info(version))
