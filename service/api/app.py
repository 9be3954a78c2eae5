"""``create_app(runtime)``: the FastAPI app over one :class:`~service.bootstrap.Runtime`.

The lifespan starts the runtime (loads the active model, starts the zenoh node
when configured) and closes it on shutdown, so ``uvicorn`` handling SIGINT /
SIGTERM stops everything cleanly.  Handlers stay thin: parse, call one engine
use case, serialise.  OpenAPI is served at ``/docs`` and ``/openapi.json``.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import Depends, FastAPI

from service.api import errors, openapi, routes_dashboard
from service.api.deps import site_path
from service.api.fast_localize import LocalizeFastPath
from service.api.forwarding import Forwarding, replayer
from service.api.middleware import BodyLimit, RequestMetrics
from service.api.routes import info, localize, models, observations, sites
from service.bootstrap import Runtime

DESCRIPTION = (
    "Bearing-only robot localization (Keeratipranon & Maire 2005). Bearings are radians unless `unit` is `deg`; "
    "`null` means a landmark was not seen. When an API key is configured, mutating routes need "
    "`Authorization: Bearer <key>`."
)


def create_app(runtime: Runtime, *, manage_runtime: bool = True) -> FastAPI:
    """The REST app over ``runtime``; with ``manage_runtime`` its lifespan starts and closes the runtime."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if manage_runtime:
            runtime.start()
        if runtime.cluster is not None:  # forwarded requests replay through this app, on this loop
            runtime.cluster.attach(replayer(app, asyncio.get_running_loop()))
        try:
            yield
        finally:
            if manage_runtime:
                runtime.close()

    app = FastAPI(title="bearloc", version="0.1.0", description=DESCRIPTION, lifespan=lifespan)
    app.state.runtime = runtime
    for site_scoped in (localize.router, observations.router, models.router, info.site_router):
        app.include_router(site_scoped)  # the default site
        app.include_router(
            site_scoped,
            prefix="/sites/{site}",
            dependencies=[Depends(site_path)],
            responses={404: {"description": "no such site (named in the answer)"}},
        )
    app.include_router(sites.router)
    app.include_router(info.router)
    app.include_router(routes_dashboard.router)  # GET / (dashboard page) and GET /events (live stream)
    errors.install(app)
    openapi.install(app)
    # added last = outermost: metrics see every answer, the 413s of the body limit included;
    # the one-query /localize shortcut sits inside the body limit (see service/api/fast_localize.py)
    app.add_middleware(LocalizeFastPath)
    if runtime.cluster is not None:  # replica mode: a site owned elsewhere is asked of its owner
        roots = frozenset(
            str(getattr(r, "path", "")).split("/")[1]
            for router in (localize.router, observations.router, models.router, info.site_router)
            for r in router.routes
        )

        def templates() -> list[str]:  # read on the first forwarded request, once every route is in
            return list(app.openapi()["paths"])

        app.add_middleware(Forwarding, runtime=runtime, default_roots=roots, templates=templates)
    app.add_middleware(BodyLimit, max_bytes=runtime.settings.api.max_body_bytes)
    app.add_middleware(RequestMetrics, telemetry=runtime.telemetry)
    return app
