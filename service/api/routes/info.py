"""Read-only service facts: world, robots, health, readiness, Prometheus metrics."""

from __future__ import annotations

import json
from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response

from service import wire
from service.api.deps import get_engine, json_response
from service.api.openapi import STORE_UNAVAILABLE
from service.engine import Engine
from service.store import StoreReadOnlyError, StoreUnavailableError
from service.telemetry import CONTENT_TYPE

router = APIRouter(tags=["service"])
#: the routes of one site (served with and without ``/sites/{site}``)
site_router = APIRouter(tags=["service"])

EngineDep = Annotated[Engine, Depends(get_engine)]


@site_router.get("/world", response_model=wire.WorldInfo, summary="Room, cell grid, landmarks, cell centres")
def world(engine: EngineDep) -> Response:
    """The ground the service models."""
    return json_response(engine.world_info())


@site_router.get(
    "/robots",
    response_model=wire.RobotList,
    responses=STORE_UNAVAILABLE,
    summary="Robots seen (observations) and alive (zenoh)",
)
def robots(engine: EngineDep) -> Response:
    """Every robot heard from, with liveliness, last observation time and count."""
    return json_response(engine.robots())


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    """Always ``{"status": "ok"}`` while the process serves HTTP."""
    return {"status": "ok"}


@router.get(
    "/readyz",
    responses={503: {"description": "not ready: the store is read-only or unavailable (the body says which)"}},
    summary="Readiness: the store answers; says whether a model is active",
)
def readyz(request: Request) -> Response:
    """200 when every site's store answers (ingest works), 503 otherwise; ``model_version`` (the default site's)
    is null until a model is active.

    A read-only store (file, folder or file system not writable) is 503 with an
    ``error`` starting ``store read-only:`` (naming the site when it is not the
    default one) while reads are still served; it turns 200 by itself once the
    file can be written again.
    """
    sites = request.app.state.runtime.sites
    engine = sites.default if sites.owns(sites.settings.default_site) else None  # replica mode: maybe elsewhere
    for site in sites:
        which = "" if site is engine else f" of site {site.site.id!r}"
        try:
            site.store.max_observation_id()
            site.store.check_writable()
        except StoreReadOnlyError as exc:
            snap = site.snapshot
            serving = "no model active" if snap is None else f"serving reads from model version {snap.version}"
            reply = wire.ErrorReply(error=f"store read-only{which}: {exc}; {serving}", field="store", status=503)
            return json_response(reply, status_code=503)
        except StoreUnavailableError as exc:  # any other store failure means "not ready", with its reason
            reply = wire.ErrorReply(error=exc.message + which, field="store", status=503)
            return json_response(reply, status_code=503)
    snap = None if engine is None else engine.snapshot
    body = {"ready": True, "model_version": None if snap is None else snap.version}
    return Response(content=json.dumps(body), media_type="application/json")


@router.get(
    "/metrics",
    summary="Prometheus text exposition",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE.split(";")[0]: {"schema": {"type": "string"}}}}},
)
def metrics(request: Request) -> Response:
    """Requests and latency by route, observations ingested, bad samples dropped, model version: the process's
    metrics, whichever sites it serves (in replica mode it may own none)."""
    return Response(content=request.app.state.runtime.telemetry.render(), media_type=CONTENT_TYPE)
