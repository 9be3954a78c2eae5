"""Zenoh client of the bearloc service: queries with one ``get``, estimates as a stream.

The service's queryables answer exactly the documents its REST routes answer
(:mod:`service.wire` models as JSON), so :class:`ZenohClient` mirrors
:class:`client.http.HttpClient`; like it, a client acts on one site: the
service's default site (keys ``{prefix}/...``) or, with ``site=ID``, the keys
under ``{prefix}/sites/{ID}/`` (:func:`service.wire.site_prefix`).  A ``reply_err`` from the service (body: a
:class:`service.wire.ErrorReply`) raises the matching
:class:`client.errors.ServiceError`; no reply at all raises
:class:`client.errors.TransportError`.
"""

from __future__ import annotations

import contextlib
import json
import queue
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from service import wire
from service.zenoh_config import zenoh_reason

from .errors import ServiceError, TransportError, from_body
from .queries import BearingsArg, bearings_value, body_json, build, check_site_id, localize_query
from .zenoh_config import Mode, session_config

if TYPE_CHECKING:
    from types import TracebackType

_M = TypeVar("_M", bound=BaseModel)


class EstimateStream:
    """Estimates published for one robot (or all, ``"*"``), in arrival order; iterate or :meth:`get`.

    The zenoh callback only hands each sample to a bounded queue (when the
    queue is full the newest sample is dropped and counted in ``dropped``);
    decoding happens in the reader's thread.
    """

    def __init__(self, session: zenoh.Session, key: str, maxsize: int) -> None:
        self._queue: queue.Queue[bytes] = queue.Queue(maxsize)
        self.dropped = 0
        self.key = key
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self._queue.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            self.dropped += 1

    def get(self, timeout: float | None = None) -> wire.Estimate | None:
        """The next estimate, waiting up to ``timeout`` seconds (forever when ``None``); ``None`` on timeout.

        Raises:
            TransportError: a published sample is not an Estimate.
        """
        try:
            raw = self._queue.get(timeout=timeout)
        except queue.Empty:
            return None
        try:
            return wire.Estimate.model_validate_json(raw)
        except ValidationError as e:
            raise TransportError(f"a sample on {self.key} is not an Estimate: {e}") from e

    def __iter__(self) -> Iterator[wire.Estimate]:
        while True:
            est = self.get()
            if est is not None:
                yield est

    def close(self) -> None:
        """Stop receiving."""
        self._subscriber.undeclare()


class ZenohClient:
    """A zenoh session talking to a bearloc service; a context manager.

    Args:
        connect: endpoints to connect to (the service's listener or a router).
        mode: ``"peer"`` or ``"client"``.
        prefix: first chunk of every key (the service's ``BEARLOC_ZENOH__PREFIX``).
        timeout: seconds to wait for a query's reply.
        listen: endpoints to listen on (``None``: a free loopback port for a peer).
        username, password: zenoh user/password authentication.
        site: the site to act on (keys under ``{prefix}/sites/{site}``); ``None``: the service's default site.
            An id that is not 1-64 of ``[A-Za-z0-9_.-]`` raises InvalidInputError (field ``site``) here.

    Attributes:
        prefix: the service's prefix (``zenoh.prefix``).
        keys: what the client's keys start with: ``prefix``, or ``{prefix}/sites/{site}``.
    """

    def __init__(
        self,
        connect: Sequence[str] = ("tcp/127.0.0.1:7447",),
        mode: Mode = "peer",
        prefix: str = wire.DEFAULT_PREFIX,
        timeout: float = 5.0,
        listen: Sequence[str] | None = None,
        username: str | None = None,
        password: str | None = None,
        site: str | None = None,
    ) -> None:
        self.prefix = prefix
        self.site = check_site_id(site)
        self.keys = prefix if site is None else wire.site_prefix(site, prefix)
        self.timeout = timeout
        try:
            self._session = zenoh.open(session_config(connect, listen, mode, username, password))
        except zenoh.ZError as e:  # a malformed endpoint, nothing listening (client mode), refused credentials
            raise TransportError(f"cannot open a zenoh session to {', '.join(connect)}: {zenoh_reason(e)}") from None
        self._streams: list[EstimateStream] = []

    def _query(self, model: type[_M], key: str, body: BaseModel | None) -> _M:
        """One ``get`` on ``key``; the first reply decoded as ``model`` (or raised as an error)."""
        payload = body_json(body) if body is not None else None
        replies = self._session.get(
            key, payload=payload, encoding=zenoh.Encoding.APPLICATION_JSON, timeout=self.timeout
        )
        for reply in replies:
            if reply.ok is not None:
                raw = reply.ok.payload.to_bytes()
                try:
                    return model.model_validate_json(raw)
                except ValidationError as e:
                    raise TransportError(f"the reply on {key} is not a {model.__name__}: {e}") from e
            if reply.err is not None:
                refusal = reply.err.payload.to_bytes()
                if not _is_error_reply(refusal):  # zenoh's own error (e.g. "Timeout"), not the service's refusal
                    text = refusal.decode("utf-8", errors="replace")
                    raise TransportError(f"no answer on {key} within {self.timeout:g} s (zenoh: {text})")
                error: ServiceError = from_body(422, refusal)
                raise error
        serves = f", and does it serve the site {self.site!r}" if self.site is not None else ""
        raise TransportError(
            f"no service answered on {key} (waited up to {self.timeout:g} s): is it running and reachable{serves}?"
        )

    def localize(
        self,
        bearings: BearingsArg | wire.LocalizeQuery,
        unit: wire.Unit = "rad",
        metric: wire.Metric = "auto",
        robot_id: str | None = None,
        frame: wire.Frame = "world",
    ) -> wire.Estimate:
        """Which cell ``bearings`` (a list in the site's landmark order, or ``{landmark id: bearing}``; in
        ``frame``) were seen in: one ``get`` on ``{keys}/localize``."""
        query = localize_query(bearings, unit, metric, robot_id, frame)
        return self._query(wire.Estimate, wire.localize_key(self.keys), query)

    def localize_batch(self, queries: Sequence[wire.LocalizeQuery]) -> list[wire.Estimate]:
        """Answers to several queries in order, in one ``get``."""
        batch = build(wire.LocalizeBatch, queries=list(queries))
        return list(self._query(wire.EstimateBatch, wire.localize_key(self.keys), batch).estimates)

    def distance(self, a: BearingsArg, b: BearingsArg, unit: wire.Unit = "rad") -> wire.DistanceAnswer:
        """Geodesic distance between two bearing vectors (either form): one ``get`` on ``{keys}/distance``."""
        query = build(wire.DistanceQuery, a=bearings_value(a), b=bearings_value(b), unit=unit)
        return self._query(wire.DistanceAnswer, wire.distance_key(self.keys), query)

    def models(self) -> wire.ModelList:
        """The site's model versions: one ``get`` on ``{keys}/models``."""
        return self._query(wire.ModelList, wire.models_key(self.keys), None)

    def subscribe_estimates(self, robot_id: str = "*", maxsize: int = 10_000) -> EstimateStream:
        """A stream of the estimates the service publishes for ``robot_id`` (``"*"``: every robot) in the client's
        site (``{keys}/robot/{id}/estimate``)."""
        stream = EstimateStream(self._session, wire.estimate_key(robot_id, self.keys), maxsize)
        self._streams.append(stream)
        return stream

    def close(self) -> None:
        """Undeclare the streams and close the session."""
        for stream in self._streams:
            with contextlib.suppress(zenoh.ZError):
                stream.close()
        self._streams.clear()
        self._session.close()

    def __enter__(self) -> ZenohClient:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _is_error_reply(body: bytes) -> bool:
    """Whether a ``reply_err`` body is the service's :class:`service.wire.ErrorReply` (a JSON object with ``error``)."""
    try:
        doc = json.loads(body)
    except ValueError:
        return False
    return isinstance(doc, dict) and "error" in doc
