"""Where a simulated robot walks: the site it works in, and the room it simulates bearings in.

A robot needs every landmark's position to simulate its bearings, so it needs
a site document, from one of (first match wins):

* ``--site-file FILE``: a JSON or TOML site document
  (:func:`service.core.site.load_site_file`); the robot works in that site
  (its id), and ``--site`` may only repeat that id.  With ``--url`` too, the
  service's document of that id must have the same room, grid and landmark
  ids in the same order (:func:`check_same_layout`); its landmark positions
  may differ, so a file can place landmarks the service only knows by id;
* ``--site ID``: the document the service serves at ``GET /sites/{ID}``, from
  ``--url`` (default ``$BEARLOC_URL`` or ``http://127.0.0.1:8000``);
* ``--url`` alone: the service's default site at ``GET /world`` (the legacy keys);
* nothing: the paper's room, as the service's default site (``--world paper``,
  the old spelling, means the same).

A site with any landmark of unknown position is refused here
(:class:`UnplacedSiteError`), before the robot opens a zenoh session.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from client.errors import BearlocClientError
from client.http import DEFAULT_URL, HttpClient
from client.queries import check_site_id
from service import wire
from service.core.errors import InvalidInputError
from service.core.site import Site, load_site_file
from service.core.world import World, preset


class UnplacedSiteError(InvalidInputError):
    """The site has landmarks without x/y: its bearings cannot be simulated."""


@dataclass(frozen=True)
class Ground:
    """The robot's site and room.

    Attributes:
        site: the site document the robot walks in.
        keys_site: the site whose zenoh keys the robot uses, ``None`` for the default site's legacy keys
            (``bearloc/robot/{id}/...``).
    """

    site: Site
    keys_site: str | None

    @property
    def world(self) -> World:
        """The room the robot walks in and simulates bearings in (every landmark placed)."""
        return self.site.world


def site_of_world_info(info: wire.WorldInfo) -> Site:
    """The site a service describes at ``GET /world`` (``name`` is its id)."""
    return Site.from_document(
        {
            "id": info.name,
            "width": info.width,
            "height": info.height,
            "rows": info.rows,
            "cols": info.cols,
            "landmarks": [lm.model_dump() for lm in info.landmarks],
        }
    )


def service_url(url: str | None) -> str:
    """The service URL a site is fetched from: ``url``, else ``$BEARLOC_URL``, else the client's default."""
    return url or os.environ.get("BEARLOC_URL") or DEFAULT_URL


def fetch_site(url: str, site_id: str | None) -> Site:
    """The document of ``site_id`` (``GET /sites/{id}``), or with ``None`` the default site's (``GET /world``).

    Raises the client's errors: TransportError when the service cannot be reached, NotFoundError (404) for a
    site it does not serve.
    """
    with HttpClient(url) as http:
        if site_id is None:
            return site_of_world_info(http.world())
        # the document's keys only: a replica adds who owns the site (``owner``, ``alive``), no part of a document
        return Site.from_document(http.site_info(site_id).model_dump(include=set(wire.SiteInfo.model_fields)))


def resolve_ground(
    site_id: str | None, site_file: str | Path | None, url: str | None, world: str | None = None
) -> Ground:
    """Where the robot walks, from its options (see the module docs); refuses an unplaced site.

    Raises:
        InvalidInputError: a site file that cannot be read or is not a site, ``--site`` naming another id than
            the file, ``--world`` given with a site, an odd site id; UnplacedSiteError for a site with landmarks
            of unknown position.
        client.errors.BearlocClientError: the site could not be fetched from the service.
    """
    if world is not None and (site_id is not None or site_file is not None):
        raise InvalidInputError("--world is the old name of the paper room: give it or --site/--site-file, not both")
    if site_file is not None:
        site = load_site_file(site_file)
        if site_id is not None and site_id != site.id:
            raise InvalidInputError(f"--site {site_id!r} but the site file {str(site_file)!r} is site {site.id!r}")
        if url is not None:
            try:
                served = fetch_site(url, site.id)
            except BearlocClientError as exc:  # unreachable, or no such site there: say which, in one line
                raise InvalidInputError(f"cannot check site {site.id!r} of the site file at {url}: {exc}") from None
            check_same_layout(site, served)
        ground = Ground(site, site.id)
    elif site_id is not None:
        check_site_id(site_id)
        ground = Ground(fetch_site(service_url(url), site_id), site_id)
    elif url is not None:
        ground = Ground(fetch_site(url, None), None)
    else:
        ground = Ground(Site.from_world(preset(world or "paper")), None)
    refuse_unplaced(ground.site)
    return ground


def refuse_unplaced(site: Site) -> None:
    """UnplacedSiteError naming the landmarks of ``site`` that have no x/y (a robot cannot simulate them)."""
    if site.placed:
        return
    missing = [lm.id for lm in site.landmarks if not lm.placed]
    raise UnplacedSiteError(
        f"site {site.id!r} cannot be simulated: landmark{'s' if len(missing) > 1 else ''} "
        f"{', '.join(missing)} {'have' if len(missing) > 1 else 'has'} no x/y "
        "(a simulated robot needs every landmark's position)"
    )


def check_same_layout(mine: Site, served: Site) -> None:
    """InvalidInputError unless ``served`` (the service's document) has ``mine``'s room, grid and landmark ids in
    the same order: the robot's bearing vectors and cells must mean what the service reads them as.  Landmark
    positions are not compared (the service may not know them; the simulation must)."""
    differs = [
        f"{key} {getattr(mine, key)!r} != {getattr(served, key)!r}"
        for key in ("width", "height", "rows", "cols", "landmark_ids")
        if getattr(mine, key) != getattr(served, key)
    ]
    if differs:
        raise InvalidInputError(
            f"the site file's site {mine.id!r} is not the service's: " + "; ".join(differs) + " (file != service)"
        )
