"""Dependencies shared by the routes: the engine of the request's site, and JSON responses from wire models."""

from __future__ import annotations

from typing import Annotated

from fastapi import Path, Request, Response
from pydantic import BaseModel

from service.core.site import ID_PATTERN
from service.engine import Engine


def get_engine(request: Request) -> Engine:
    """The engine of the site in the request's path (``/sites/{site}/...``), else the default site's;
    NotFoundError (404) naming an unknown site."""
    return site_engine(request)


def site_engine(request: Request) -> Engine:
    """:func:`get_engine` without FastAPI's dependency machinery (for the hot path)."""
    engine: Engine = request.app.state.runtime.sites.get(request.path_params.get("site"))
    return engine


def known_site(request: Request) -> str:
    """The path's site id, known to this service (in replica mode: owned here or elsewhere); NotFoundError (404)
    naming an unknown one, before any check of the id's form (as :func:`get_engine` does)."""
    site: str = request.path_params["site"]
    sites = request.app.state.runtime.sites
    if sites.document(site) is None:
        sites.get(site)  # raises the NotFoundError that names the unknown site
    return site


def site_path(site: Annotated[str, Path(pattern=ID_PATTERN, description="site id")]) -> None:
    """The ``{site}`` path parameter of the site-scoped routes (checked, documented; read by :func:`get_engine`)."""


def json_response(model: BaseModel, status_code: int = 200) -> Response:
    """``model`` serialised by pydantic-core straight to bytes (no ``jsonable_encoder`` round trip)."""
    return Response(content=model.model_dump_json(), status_code=status_code, media_type="application/json")
