"""HTTP client of the bearloc REST API (httpx), typed with the wire models.

A client acts on one site: the service's default site (the routes without a
site), or with ``site=ID`` the routes under ``/sites/{ID}``.  Every method
sends and returns :mod:`service.wire` models, so what the client builds is
validated by exactly the rules the service applies.  A refused
request raises a :class:`client.errors.ServiceError` subclass carrying the
server's reason and the field at fault; a service that cannot be reached
raises :class:`client.errors.TransportError`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

import httpx
from pydantic import BaseModel, ValidationError

from service import wire

from .errors import TransportError, from_body
from .queries import BearingsArg, bearings_value, body_json, build, check_site_id, localize_query

if TYPE_CHECKING:
    from types import TracebackType

_M = TypeVar("_M", bound=BaseModel)

DEFAULT_URL = "http://127.0.0.1:8000"


class HttpClient:
    """A connection pool to one bearloc service; a context manager.

    Args:
        base_url: the service root, e.g. ``http://127.0.0.1:8000``.
        api_key: sent as ``Authorization: Bearer <key>`` (needed by mutating
            routes when the service has ``BEARLOC_API_KEY`` set).
        timeout: seconds per request.
        transport: an ``httpx`` transport (tests may pass one); normally ``None``.
        site: the site to act on (its routes under ``/sites/{site}``); ``None``: the service's default site.
            An id that is not 1-64 of ``[A-Za-z0-9_.-]`` raises InvalidInputError (field ``site``) here.
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        timeout: float = 10.0,
        transport: httpx.BaseTransport | None = None,
        site: str | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.base_url = base_url.rstrip("/")
        self.site = check_site_id(site)
        #: what the site's routes start with: ``""`` (the default site) or ``/sites/{site}``
        self.site_root = "" if site is None else f"/sites/{site}"
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout, transport=transport)

    # -- plumbing ---------------------------------------------------------------------------

    def _request(self, method: str, path: str, body: BaseModel | None = None) -> httpx.Response:
        content = body_json(body).encode() if body is not None else None
        headers = {"Content-Type": "application/json"} if content is not None else None
        try:
            response = self._http.request(method, path, content=content, headers=headers)
        except httpx.HTTPError as e:
            raise TransportError(f"{method} {self.base_url}{path} failed: {e}") from e
        if response.status_code >= 400:
            raise from_body(response.status_code, response.content)
        return response

    def _call(self, model: type[_M], method: str, path: str, body: BaseModel | None = None) -> _M:
        response = self._request(method, path, body)
        try:
            return model.model_validate_json(response.content)
        except ValidationError as e:
            raise TransportError(f"{method} {path}: the answer is not a {model.__name__}: {e}") from e

    # -- use cases --------------------------------------------------------------------------

    def localize(
        self,
        bearings: BearingsArg | wire.LocalizeQuery,
        unit: wire.Unit = "rad",
        metric: wire.Metric = "auto",
        robot_id: str | None = None,
        frame: wire.Frame = "world",
    ) -> wire.Estimate:
        """Which cell ``bearings`` were seen in: ``POST /localize`` (of the client's site).

        ``bearings``: one per landmark in the site's order (``None`` = unseen), or ``{landmark id: bearing}``
        (ids left out = unseen); ``frame="robot"``: counter-clockwise from the robot's own heading."""
        query = localize_query(bearings, unit, metric, robot_id, frame)
        return self._call(wire.Estimate, "POST", self.site_root + "/localize", query)

    def localize_batch(self, queries: Sequence[wire.LocalizeQuery]) -> list[wire.Estimate]:
        """Answers to several queries in order: ``POST /localize`` with ``{"queries": [...]}``."""
        batch = build(wire.LocalizeBatch, queries=list(queries))
        return list(self._call(wire.EstimateBatch, "POST", self.site_root + "/localize", batch).estimates)

    def distance(self, a: BearingsArg, b: BearingsArg, unit: wire.Unit = "rad") -> wire.DistanceAnswer:
        """Geodesic distance between two bearing vectors (either form), with its path: ``POST /distance``."""
        query = build(wire.DistanceQuery, a=bearings_value(a), b=bearings_value(b), unit=unit)
        return self._call(wire.DistanceAnswer, "POST", self.site_root + "/distance", query)

    def observe(self, observations: wire.Observation | Sequence[wire.Observation]) -> wire.Accepted:
        """Store observations (survey ones train the model online): ``POST /observations``."""
        items = [observations] if isinstance(observations, wire.Observation) else list(observations)
        return self._call(
            wire.Accepted, "POST", self.site_root + "/observations", build(wire.ObservationBatch, observations=items)
        )

    def models(self) -> wire.ModelList:
        """Every stored model version and which one is active: ``GET /models``."""
        return self._call(wire.ModelList, "GET", self.site_root + "/models")

    def train(self, activate: bool = True) -> wire.TrainAnswer:
        """Train a new version from the stored observations: ``POST /models/train``."""
        return self._call(
            wire.TrainAnswer, "POST", self.site_root + "/models/train", build(wire.TrainRequest, activate=activate)
        )

    def world(self) -> wire.WorldInfo:
        """The room, cell grid, landmarks and cell centres of the client's site: ``GET /world``."""
        return self._call(wire.WorldInfo, "GET", self.site_root + "/world")

    def robots(self) -> wire.RobotList:
        """The robots the service has heard from: ``GET /robots``."""
        return self._call(wire.RobotList, "GET", self.site_root + "/robots")

    def sites(self) -> wire.SiteList:
        """Every site the service serves, and its default one: ``GET /sites``."""
        return self._call(wire.SiteList, "GET", "/sites")

    def site_info(self, site: str | None = None) -> wire.SiteInfo:
        """The document of ``site`` (default: the client's site, else the service's default site):
        ``GET /sites/{site}``; NotFoundError (404) for a site the service does not serve."""
        name = check_site_id(site) or self.site
        if name is None:
            name = self.sites().default
        response = self._request("GET", f"/sites/{name}")
        model = wire.SiteEntry if b'"owner"' in response.content else wire.SiteInfo  # replica mode names the owner
        try:
            return model.model_validate_json(response.content)
        except ValidationError as e:
            raise TransportError(f"GET /sites/{name}: the answer is not a {model.__name__}: {e}") from e

    def add_site(self, document: wire.SiteInfo | Mapping[str, Any]) -> wire.SiteInfo:
        """Serve a new site from its document: ``POST /sites`` (the same document again is accepted as is;
        another document under an existing id is refused, 409, naming what differs)."""
        body = document if isinstance(document, wire.SiteInfo) else build(wire.SiteInfo, **dict(document))
        return self._call(wire.SiteInfo, "POST", "/sites", body)

    def metrics_text(self) -> str:
        """The Prometheus exposition text: ``GET /metrics``."""
        return self._request("GET", "/metrics").text

    def get_json(self, path: str) -> Any:
        """Any other GET route of the client's site (``path`` under ``/sites/{site}`` when it has one), parsed as
        JSON: e.g. ``/observations?robot=r1`` or a model report."""
        return self._request("GET", self.site_root + path).json()

    # -- life cycle -------------------------------------------------------------------------

    def close(self) -> None:
        """Close the connection pool."""
        self._http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
