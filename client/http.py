"""HTTP client of the bearloc REST API (httpx), typed with the wire models.

Every method sends and returns :mod:`service.wire` models, so what the client
builds is validated by exactly the rules the service applies.  A refused
request raises a :class:`client.errors.ServiceError` subclass carrying the
server's reason and the field at fault; a service that cannot be reached
raises :class:`client.errors.TransportError`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, TypeVar

import httpx
from pydantic import BaseModel, ValidationError

from service import wire

from .errors import TransportError, from_body
from .queries import build, localize_query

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
    """

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        api_key: str | None = None,
        timeout: float = 10.0,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        headers = {"Authorization": f"Bearer {api_key}"} if api_key else {}
        self.base_url = base_url.rstrip("/")
        self._http = httpx.Client(base_url=self.base_url, headers=headers, timeout=timeout, transport=transport)

    # -- plumbing ---------------------------------------------------------------------------

    def _request(self, method: str, path: str, body: BaseModel | None = None) -> httpx.Response:
        content = body.model_dump_json().encode() if body is not None else None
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
        bearings: Sequence[float | None] | wire.LocalizeQuery,
        unit: wire.Unit = "rad",
        metric: wire.Metric = "auto",
        robot_id: str | None = None,
    ) -> wire.Estimate:
        """Which cell ``bearings`` (one per landmark, ``None`` = unseen) were seen in: ``POST /localize``."""
        query = localize_query(bearings, unit, metric, robot_id)
        return self._call(wire.Estimate, "POST", "/localize", query)

    def localize_batch(self, queries: Sequence[wire.LocalizeQuery]) -> list[wire.Estimate]:
        """Answers to several queries in order: ``POST /localize`` with ``{"queries": [...]}``."""
        batch = build(wire.LocalizeBatch, queries=list(queries))
        return list(self._call(wire.EstimateBatch, "POST", "/localize", batch).estimates)

    def distance(
        self, a: Sequence[float | None], b: Sequence[float | None], unit: wire.Unit = "rad"
    ) -> wire.DistanceAnswer:
        """Geodesic distance between two bearing vectors, with its path: ``POST /distance``."""
        query = build(wire.DistanceQuery, a=list(a), b=list(b), unit=unit)
        return self._call(wire.DistanceAnswer, "POST", "/distance", query)

    def observe(self, observations: wire.Observation | Sequence[wire.Observation]) -> wire.Accepted:
        """Store observations (survey ones train the model online): ``POST /observations``."""
        items = [observations] if isinstance(observations, wire.Observation) else list(observations)
        return self._call(wire.Accepted, "POST", "/observations", build(wire.ObservationBatch, observations=items))

    def models(self) -> wire.ModelList:
        """Every stored model version and which one is active: ``GET /models``."""
        return self._call(wire.ModelList, "GET", "/models")

    def train(self, activate: bool = True) -> wire.TrainAnswer:
        """Train a new version from the stored observations: ``POST /models/train``."""
        return self._call(wire.TrainAnswer, "POST", "/models/train", build(wire.TrainRequest, activate=activate))

    def world(self) -> wire.WorldInfo:
        """The room, cell grid and landmarks the service models: ``GET /world``."""
        return self._call(wire.WorldInfo, "GET", "/world")

    def robots(self) -> wire.RobotList:
        """The robots the service has heard from: ``GET /robots``."""
        return self._call(wire.RobotList, "GET", "/robots")

    def metrics_text(self) -> str:
        """The Prometheus exposition text: ``GET /metrics``."""
        return self._request("GET", "/metrics").text

    def get_json(self, path: str) -> Any:
        """Any other GET route, parsed as JSON (e.g. a model report)."""
        return self._request("GET", path).json()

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
