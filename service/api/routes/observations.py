"""``POST /observations`` (one or a batch; 202 after the commit) and ``GET /observations``."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import BaseModel, Field
from starlette.concurrency import run_in_threadpool

from service import wire
from service.api.auth import require_api_key
from service.api.body import parse_one_or_batch
from service.api.deps import get_engine, json_response
from service.api.openapi import API_KEY, STORE_UNAVAILABLE, body_of
from service.engine import Engine

router = APIRouter(tags=["observations"])

EngineDep = Annotated[Engine, Depends(get_engine)]


class StoredObservationOut(BaseModel):
    """One stored observation; bearings in radians (wrapped), ``null`` = unseen."""

    id: int
    robot_id: str
    t: float | None
    received: float = Field(description="unix time the service committed it, seconds")
    bearings: list[float | None]
    unit: str = "rad"
    position: wire.Position | None
    cell: int | None = Field(description="true cell: the one sent, or the cell of the position sent")
    source: str = Field(description="front door it came through: rest | zenoh")
    frame: str = Field(default="world", description="world or robot: the frame its bearings were sent in")
    heading: float | None = Field(default=None, description="the true heading sent with it, radians (robot frame)")


class ObservationPage(BaseModel):
    """Newest observations first."""

    observations: list[StoredObservationOut]


@router.post(
    "/observations",
    status_code=202,
    response_model=wire.Accepted,
    dependencies=[Depends(require_api_key)],
    openapi_extra=body_of(wire.Observation, wire.ObservationBatch),
    responses={
        **API_KEY,
        **STORE_UNAVAILABLE,
        422: {"description": "invalid input, with the field at fault"},
    },
    summary="Store observations (one or {'observations': [...]}); 202 once committed",
)
async def post_observations(request: Request, engine: EngineDep) -> Response:
    """Store one observation or a batch in one transaction; answers ``{"accepted": n}`` after the commit.

    Labelled observations (with ``position`` or ``cell``) also update the active model online.
    """
    telemetry = engine.telemetry
    try:
        doc = parse_one_or_batch(await request.body(), wire.Observation, wire.ObservationBatch, "observations")
    except Exception:
        telemetry.count_bad_sample("rest", "validation")
        raise
    items = doc.observations if isinstance(doc, wire.ObservationBatch) else [doc]
    single = not isinstance(doc, wire.ObservationBatch)
    await run_in_threadpool(lambda: engine.observe_many(items, source="rest", single=single))
    return json_response(wire.Accepted(accepted=len(items)), status_code=202)


@router.get(
    "/observations", response_model=ObservationPage, responses=STORE_UNAVAILABLE, summary="Newest stored observations"
)
def get_observations(
    engine: EngineDep,
    robot: Annotated[str | None, Query(pattern=wire.ROBOT_ID_PATTERN, description="only this robot's")] = None,
    limit: Annotated[int, Query(ge=1, le=wire.MAX_BATCH, description="at most this many")] = 100,
) -> ObservationPage:
    """The newest ``limit`` observations (of ``robot`` when given), newest first."""
    rows = engine.store.list_observations(robot_id=robot, limit=limit)
    return ObservationPage(
        observations=[
            StoredObservationOut(
                id=r.id,
                robot_id=r.robot_id,
                t=r.t,
                received=r.received,
                bearings=r.bearings,
                position=None if r.position is None else wire.Position(x=r.position[0], y=r.position[1]),
                cell=r.cell,
                source=r.source,
                frame=r.frame,
                heading=r.heading,
            )
            for r in rows
        ]
    )
