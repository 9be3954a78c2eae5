"""Sites: ``POST /sites`` (add one, with its document), ``GET /sites``, ``GET /sites/{site}``, ``DELETE /sites/{site}``.

A site document is JSON (or TOML with ``Content-Type: application/toml``);
posting the same document again is 200, another document under an existing id
409 naming what differs.  The routes of one site live under ``/sites/{site}/``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from service import wire
from service.api.auth import require_api_key
from service.api.deps import json_response, site_path
from service.api.openapi import API_KEY, STORE_UNAVAILABLE
from service.core.site import Site, parse_site_text
from service.sites import Sites

if TYPE_CHECKING:
    from service.cluster import Cluster

router = APIRouter(prefix="/sites", tags=["sites"])


def _sites(request: Request) -> Sites:
    sites: Sites = request.app.state.runtime.sites
    return sites


def site_info(site: Site) -> wire.SiteInfo:
    """The wire form of a site's document."""
    return wire.SiteInfo.model_validate(site.to_document())


def site_entry(site: Site, request: Request) -> wire.SiteInfo:
    """A site's document; in replica mode with its owner and whether it is alive."""
    cluster: Cluster | None = request.app.state.runtime.cluster
    if cluster is None:
        return site_info(site)
    owner = cluster.owner_of(site.id)
    alive = owner is not None
    return wire.SiteEntry(**site.to_document(), owner=owner or cluster.lease_owner(site.id), alive=alive)


@router.get("", response_model=wire.SiteList, summary="Every site, and the default one")
def list_sites(request: Request) -> Response:
    """The sites this service serves, in the order they were added (replica mode: each with its owner)."""
    sites = _sites(request)
    entries = [site_entry(s, request) for s in sites.documents()]
    return json_response(wire.SiteList(sites=entries, default=sites.settings.default_site))


@router.post(
    "",
    response_model=wire.SiteInfo,
    status_code=201,
    dependencies=[Depends(require_api_key)],
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/SiteInfo"}}},
        }
    },
    responses={
        **API_KEY,
        **STORE_UNAVAILABLE,
        200: {"description": "the same document was already there"},
        409: {"description": "another document has this id (what differs is named)"},
        422: {"description": "an invalid document, with the field at fault"},
    },
    summary="Add a site (201), or find the same document already there (200)",
)
async def add_site(request: Request) -> Response:
    """Serve a new site at once (REST and zenoh), from its document; it persists in the store."""
    toml = "toml" in request.headers.get("content-type", "")
    site = parse_site_text((await request.body()).decode("utf-8", errors="replace"), toml=toml)
    document, created = await run_in_threadpool(_sites(request).add, site)
    if created and request.app.state.runtime.cluster is not None:
        request.app.state.runtime.cluster.wake()  # claim it now, not at the next tick
    return json_response(site_info(document), status_code=201 if created else 200)


@router.get(
    "/{site}",
    response_model=wire.SiteEntry | wire.SiteInfo,
    dependencies=[Depends(site_path)],
    responses={404: {"description": "no such site"}},
    summary="One site's document (replica mode: with its owner)",
)
def get_site(site: str, request: Request) -> Response:
    """The document of ``site``."""
    sites = _sites(request)
    document = sites.document(site)
    if document is None:
        sites.get(site)  # the 404 naming the known sites
        raise AssertionError("unreachable")
    return json_response(site_entry(document, request))


@router.delete(
    "/{site}",
    status_code=204,
    dependencies=[Depends(require_api_key), Depends(site_path)],
    responses={
        **API_KEY,
        404: {"description": "no such site"},
        409: {"description": "the default site, or a site holding observations without ?purge=true"},
    },
    summary="Stop serving a site and delete its data",
)
async def delete_site(
    site: str,
    request: Request,
    purge: Annotated[bool, Query(description="delete the site's observations and models too")] = False,
) -> Response:
    """Forget ``site``; 409 while it holds observations unless ``purge=true``."""
    await run_in_threadpool(lambda: _sites(request).remove(site, purge=purge))
    return Response(status_code=204)
