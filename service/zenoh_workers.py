"""The zenoh node's worker loops, and :class:`Endpoints`: a group of declared entities and their worker threads.

Both layouts of the node use the same loops: the single-process layout (one
group of wildcard entities for every site, :mod:`service.zenoh_node`) and the
replica layout (one group of exact keys per owned site, :mod:`service.cluster`).
A queryable's *scope* says which site its queries are for: ``None`` for the
wildcard queryable of every site's keys (``P/sites/*/name``: the site is read
from each query's key), or ``(site, key)``: every query reaching it is for
``site`` (``None``: the default site) and is answered on ``key``.

Workers hold ``entity.handler`` (not the entity): pyo3 refuses to undeclare an
entity while another thread is inside its ``recv`` ("Already borrowed"),
whereas undeclaring closes the handler's channel, and ``recv`` then raises
``ZError`` once the buffered items are drained; that is how workers stop.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

import zenoh
from pydantic import BaseModel

from service import wire
from service.channel_poll import PollingReceiver
from service.core.errors import BearlocError, NotFoundError
from service.settings import ZenohSettings
from service.zenoh_decode import RejectedInputError, load_json, validate
from service.zenoh_ingest import Ingest
from service.zenoh_replies import compute, payload, send

if TYPE_CHECKING:
    from service.engine import Engine
    from service.sites import Sites

log = logging.getLogger("bearloc.zenoh")

#: how long closing waits for each worker thread, seconds
JOIN_TIMEOUT_S = 10.0
_ROBOT_ID = re.compile(wire.ROBOT_ID_PATTERN)
#: a queryable's scope: ``None`` (every site's wildcard queryable) or ``(site or None for the default, reply key)``
Scope = tuple[str | None, zenoh.KeyExpr] | None
Answer = Callable[["Engine", bytes | None], BaseModel]


def answer_distance(engine: Engine, body: bytes | None) -> BaseModel:
    return engine.distance(validate(wire.DistanceQuery, load_json(body)))


def answer_models(engine: Engine, body: bytes | None) -> BaseModel:
    return engine.list_models()


#: the plain queryables besides ``localize``: name -> its answer
ANSWERS: dict[str, Answer] = {"distance": answer_distance, "models": answer_models}


class Endpoints:
    """Declared subscribers, queryables and tokens and the worker threads draining them; :meth:`close` undeclares
    everything (the workers finish what their channels hold) and joins the threads."""

    def __init__(self, session: zenoh.Session, size: int) -> None:
        self.session = session
        self._size = size
        self._entities: list[Any] = []
        self._tokens: list[zenoh.LivelinessToken] = []
        self._threads: list[threading.Thread] = []

    def subscriber(self, key: str) -> Any:
        entity = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(self._size))
        self._entities.append(entity)
        return entity.handler

    def liveliness_subscriber(self, key: str) -> Any:
        entity = self.session.liveliness().declare_subscriber(key, zenoh.handlers.FifoChannel(self._size), history=True)
        self._entities.append(entity)
        return entity.handler

    def queryable(self, key: str) -> Any:
        entity = self.session.declare_queryable(key, zenoh.handlers.FifoChannel(self._size))
        self._entities.append(entity)
        return entity.handler

    def token(self, key: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(key))

    def spawn(self, name: str, target: Callable[..., None], *args: Any) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def close(self) -> None:
        for token in self._tokens:
            quietly(token.undeclare)
        self._tokens.clear()
        for entity in self._entities:
            quietly(entity.undeclare)  # closes its channel: the worker drains it, then recv raises
        self._entities.clear()
        for thread in self._threads:
            thread.join(JOIN_TIMEOUT_S)
            if thread.is_alive():
                log.error("zenoh: worker %s did not stop within %.0f s", thread.name, JOIN_TIMEOUT_S)
        self._threads.clear()


class Workers:
    """The loops every worker thread runs, over the node's sites, ingest and telemetry."""

    def __init__(self, settings: ZenohSettings, sites: Sites, ingest: Ingest) -> None:
        self._settings = settings
        self._sites = sites
        self._telemetry = sites.telemetry
        self._prefix = settings.prefix
        self.ingest = ingest

    def engine_of(self, site: str | None) -> Engine:
        """The engine of a key's site; a sample or query on an unknown site is refused (reason ``unknown_site``)."""
        try:
            return self._sites.get(site)
        except NotFoundError as e:
            raise RejectedInputError("unknown_site", e.message, field="site", status=404) from None
        except BearlocError as e:  # a site this replica does not own (any more)
            raise RejectedInputError("not_owned", e.message, field="site", status=e.status) from None

    def ingest_loop(self, channel: zenoh.handlers.Handler[zenoh.Sample]) -> None:
        """Drain observations in batches of up to ``settings.ingest_batch``; one store transaction per batch."""
        limit = self._settings.ingest_batch
        receiver = PollingReceiver(channel)  # no polling: ingest batches, and its worker shares the GIL
        while True:
            try:
                samples = receiver.take(limit)
            except zenoh.ZError:
                return  # the subscriber was undeclared and its channel is drained
            try:
                self.ingest.store_batch(samples)
            except Exception:
                log.exception("zenoh: ingest of %d samples failed", len(samples))

    def liveliness_loop(self, channel: zenoh.handlers.Handler[zenoh.Sample]) -> None:
        """Robot tokens appearing (PUT) and disappearing (DELETE) -> ``engine.set_robot_alive``."""
        while True:
            try:
                sample = channel.recv()
            except zenoh.ZError:
                return
            key = str(sample.key_expr)
            robot_id = wire.robot_id_from_key(key)
            if robot_id is None or not _ROBOT_ID.match(robot_id):
                log.warning("zenoh: ignoring liveliness token %s (not a robot id)", sample.key_expr)
                continue
            try:
                engine = self.engine_of(wire.site_from_key(key, self._prefix))
                engine.set_robot_alive(robot_id, sample.kind == zenoh.SampleKind.PUT)
            except RejectedInputError as r:
                log.warning("zenoh: ignoring liveliness token %s: %s", key, r)
            except Exception:
                log.exception("zenoh: set_robot_alive(%s) failed", robot_id)

    def query_loop(
        self, channel: zenoh.handlers.Handler[zenoh.Query], name: str, scope: Scope, poll: bool, answer: Answer
    ) -> None:
        """Answer each query of the ``name`` queryable with ``answer(its site's engine, payload)`` as JSON, or
        ``reply_err`` with an ``ErrorReply``."""
        receiver = self.query_receiver(channel, poll)
        key = self.metric_key(name, scope)
        while True:
            try:
                (query,) = receiver.take(1)
            except zenoh.ZError:
                return
            started = time.perf_counter()
            target = self.target(query, name, scope)
            if isinstance(target, wire.ErrorReply):
                ok = send(query, target, query.key_expr)
            else:
                engine, reply_key = target
                ok = send(query, compute(partial(answer, engine, payload(query))), reply_key)
            self.count(key, int(ok), int(not ok), started)

    def target(self, query: zenoh.Query, name: str, scope: Scope) -> tuple[Engine, zenoh.KeyExpr] | wire.ErrorReply:
        """The engine a query is for, and the key to answer on.

        A queryable of one site (``scope`` given) answers every query reaching it for that site, on its own key
        (a wildcard get such as ``P/*`` gets each answer under the queryable's name).  The wildcard queryable of
        every site's keys reads the site from the query's key: ``P/sites/S/name``, or a wildcard naming one site
        (``P/sites/lab/*``), answered on ``P/sites/S/name``.  A key naming no single known site is refused.
        """
        try:
            if scope is not None:
                return self.engine_of(scope[0]), scope[1]
            key = query.key_expr
            text = str(key)
            site = wire.site_from_key(text, self._prefix)
            if site is not None and "*" not in site and "$" not in site:
                own = f"{wire.site_prefix(site, self._prefix)}/{name}"
                if "*" not in text and "$" not in text:
                    if text == own:
                        return self.engine_of(site), key
                else:
                    return self.engine_of(site), zenoh.KeyExpr(own)
        except RejectedInputError as r:
            return r.reply()
        return RejectedInputError("no_site", f"{text!r} names no single site", field="site", status=404).reply()

    def query_receiver(self, channel: zenoh.handlers.Handler[zenoh.Query], poll: bool) -> PollingReceiver[zenoh.Query]:
        """A query worker's receiver: with ``poll`` it polls ``settings.query_poll_us`` before blocking (see
        channel_poll), else it blocks at once."""
        return PollingReceiver(channel, self._settings.query_poll_us / 1e6 if poll else 0.0)

    def metric_key(self, name: str, scope: Scope) -> str:
        """The ``key`` label a queryable's queries are counted under: ``P/name`` (the default site's own keys), or
        ``P/sites/*/name`` (every other site's, so the labels stay few)."""
        default = scope is not None and scope[0] is None
        return f"{self._prefix if default else wire.site_prefix('*', self._prefix)}/{name}"

    def count(self, key: str, ok: int, failed: int, started: float) -> None:
        """Count ``ok`` answers and ``failed`` ones (``reply_err``) on ``key``, each taking the time since ``started``.

        Never raises.  Called after the group's last reply: a scrape may see a
        query's answer before its count.
        """
        try:
            seconds = time.perf_counter() - started
            if ok:
                self._telemetry.observe_queries(key, True, seconds, ok)
            if failed:
                self._telemetry.observe_queries(key, False, seconds, failed)
        except Exception:
            log.exception("zenoh: telemetry for %s failed", key)


def quietly(fn: Callable[[], object]) -> None:
    """Call ``fn``, logging instead of raising (used while tearing down)."""
    try:
        fn()
    except Exception as e:
        log.debug("zenoh: ignoring error during close: %s", e)
