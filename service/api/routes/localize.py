"""``POST /localize`` (one query or a batch) and ``POST /distance``."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response
from starlette.concurrency import run_in_threadpool

from service import wire
from service.api.body import parse_model, parse_one_or_batch
from service.api.deps import get_engine, json_response, site_engine
from service.api.openapi import body_of
from service.core.errors import BearlocError
from service.engine import Engine
from service.localize import batch_json

router = APIRouter(tags=["localize"])

EngineDep = Annotated[Engine, Depends(get_engine)]

_ERRORS: dict[int | str, dict[str, str]] = {
    409: {"description": "no model is active yet"},
    413: {"description": "body over the size limit"},
    422: {"description": "invalid input, with the field at fault"},
}


@router.post(
    "/localize",
    response_model=wire.Estimate | wire.EstimateBatch,
    openapi_extra=body_of(wire.LocalizeQuery, wire.LocalizeBatch),
    responses=_ERRORS,
    summary="Which cell a bearing vector was seen in (one query or {'queries': [...]})",
)
async def localize(request: Request) -> Response:
    """Localize one bearing vector (``LocalizeQuery``) or a batch (``{"queries": [...]}``) with the active model.

    ``metric`` is ``auto`` (the measure with the best held-out accuracy), ``euclidean``,
    ``naive_bayes`` or ``mahalanobis``; bearings are radians unless ``unit`` is ``deg``.
    """
    runtime = request.app.state.runtime  # no Depends() on the hot path: dependency resolution costs more than it saves
    engine = site_engine(request)
    q = parse_one_or_batch(await request.body(), wire.LocalizeQuery, wire.LocalizeBatch, "queries")
    if isinstance(q, wire.LocalizeBatch):
        if len(q.queries) > runtime.settings.api.inline_localize_max:  # a large batch leaves the event loop free
            body = await run_in_threadpool(lambda: batch_json(engine.localize_json(q.queries)))
        else:
            body = batch_json(engine.localize_json(q.queries))
        return Response(content=body, media_type="application/json")
    (answer,) = engine.localize_json([q])
    if isinstance(answer, BearlocError):
        raise answer
    return Response(content=answer, media_type="application/json")


@router.post(
    "/distance",
    response_model=wire.DistanceAnswer,
    responses={409: {"description": "no geodesic graph model exists yet"}, 422: _ERRORS[422]},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/DistanceQuery"}}},
        }
    },
    summary="Geodesic distance between two bearing vectors (409 until a graph model exists)",
)
async def distance(request: Request, engine: EngineDep) -> Response:
    """Geodesic distance on the bearing manifold between ``a`` and ``b``, with its path through the graph."""
    q = parse_model(await request.body(), wire.DistanceQuery)
    return json_response(await run_in_threadpool(engine.distance, q))
