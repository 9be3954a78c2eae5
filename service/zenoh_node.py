"""The zenoh front door: one session, channel-backed entities, worker threads.

What the node declares (``P`` is ``settings.prefix``, default ``bearloc``):

* subscriber ``P/robot/*/observation`` -> :meth:`Engine.observe_many` -> put
  ``P/robot/{id}/estimate`` for every observation that got an estimate;
* queryables ``P/localize`` (``LocalizeQuery`` or ``LocalizeBatch`` ->
  ``Estimate`` / ``EstimateBatch``), ``P/distance`` (``DistanceQuery`` ->
  ``DistanceAnswer``) and ``P/models`` (-> ``ModelList``); bad input gets a
  ``reply_err`` whose body is a :class:`wire.ErrorReply`;
* a liveliness token ``P/service/alive`` while it runs, and a liveliness
  subscriber on ``P/robot/*/alive`` that feeds :meth:`Engine.set_robot_alive`.

Threading: every entity is declared with a bounded ``FifoChannel``; zenoh's own
threads only push into it (no work, no zenoh calls in callbacks).  Worker
threads take from it, do the work and answer; query workers may poll their
channel for ``settings.query_poll_us`` before they block on ``handler.recv()``
(:mod:`service.channel_poll`; 0 by default, blocking at once: on a 2-core host
the polling took CPU from the threads that had work), the ingest worker blocks
at once.  A full observation
channel blocks zenoh's receive path, which pushes back through reliable,
``CongestionControl.BLOCK`` publishers to the robots, so ingest never drops.
Estimates are put with ``CongestionControl.DROP``: an estimate is only useful
while fresh, and a slow estimate reader must not stall ingest (a blocking put
here could deadlock against a robot whose own receive path is full).

Workers hold ``subscriber.handler`` (not the subscriber): pyo3 refuses to
undeclare an entity while another thread is inside its ``recv`` ("Already
borrowed"), whereas undeclaring closes the handler's channel, and ``recv`` then
raises ``ZError`` once the buffered items are drained; that is how workers stop.
"""

from __future__ import annotations

import json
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
from service.localize import batch_json
from service.settings import ZenohSettings
from service.zenoh_config import build_config, config_dict, redacted
from service.zenoh_decode import RejectedInputError, load_json, read_localize, validate
from service.zenoh_ingest import SOURCE, Ingest
from service.zenoh_replies import INTERNAL_ERROR, JSON, DropLog, compute, from_bearloc, payload, send

if TYPE_CHECKING:
    from types import TracebackType

    from service.engine import Engine
    from service.sites import Sites

log = logging.getLogger("bearloc.zenoh")

#: most waiting localize queries the worker answers as one group (scored together: ``engine.localize_json``)
LOCALIZE_COALESCE = 64
#: how long :meth:`ZenohNode.close` waits for each worker thread, seconds
JOIN_TIMEOUT_S = 10.0
_ROBOT_ID = re.compile(wire.ROBOT_ID_PATTERN)


# -- the node ------------------------------------------------------------------------------


class ZenohNode:
    """The service's zenoh session and its worker threads.

    ``start()`` opens the session and declares everything; ``close()`` undeclares,
    lets the workers drain their channels, joins them and closes the session.
    Both are idempotent; the node is also a context manager.  A closed node
    cannot be started again (build a new one).
    """

    def __init__(self, settings: ZenohSettings, sites: Sites) -> None:
        self._settings = settings
        self._sites = sites
        self._telemetry = sites.telemetry
        self._prefix = settings.prefix
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []  # subscribers and queryables, undeclared on close
        self._token: zenoh.LivelinessToken | None = None
        self._threads: list[threading.Thread] = []
        self._closed = False
        self._log_drop = DropLog()
        #: each default-site queryable's key expression, made once (its answers go on it)
        self._default_keys = {
            name: zenoh.KeyExpr(f"{self._prefix}/{name}") for name in ("localize", "distance", "models")
        }
        #: decodes, stores and answers the observation samples (its store pool lives while the workers do)
        self.ingest = Ingest(sites, self._prefix, self._engine_of, self._drop, self._put_estimate)

    # lifecycle ------------------------------------------------------------------------

    def start(self) -> ZenohNode:
        """Open the session, declare the entities, start the workers; returns ``self``."""
        with self._lock:
            if self._closed:
                raise RuntimeError("this ZenohNode was closed; build a new one")
            if self._session is not None:
                return self
            log.info("zenoh: opening session %s", json.dumps(redacted(config_dict(self._settings))))
            session = zenoh.open(build_config(self._settings))
            self._session = session
            try:
                self._declare(session)
            except BaseException:
                self._shutdown()
                raise
            return self

    def _declare(self, session: zenoh.Session) -> None:
        """Declare subscribers and queryables with bounded channels, start their workers, then the token."""
        size = self._settings.queue_size
        p = self._prefix
        every = f"{p}/**"  # the default site's keys and every site's (under {p}/sites/{site}/)
        observations = session.declare_subscriber(wire.observation_wildcard(every), zenoh.handlers.FifoChannel(size))
        robots = session.liveliness().declare_subscriber(
            wire.robot_liveliness_wildcard(every), zenoh.handlers.FifoChannel(size), history=True
        )
        self._entities += [observations, robots]
        self.ingest.start()
        for i in range(self._settings.workers):
            self._spawn(f"zenoh-ingest-{i}", self._ingest_loop, observations.handler)
        self._spawn("zenoh-liveliness", self._liveliness_loop, robots.handler)
        answers: dict[str, Callable[[Engine, bytes | None], BaseModel]] = {
            "distance": self._answer_distance,
            "models": self._answer_models,
        }
        # per kind, a queryable on the default site's own key (P/localize: an exact key routes a query about 15 %
        # faster than a wildcard, bench.service_zenoh) whose worker polls, and one on every site's (P/sites/*/...)
        # whose worker blocks at once (two polling workers would spin against each other on two cores)
        for prefix, sites in ((p, False), (wire.site_prefix("*", p), True)):
            suffix, poll = ("-sites", False) if sites else ("", True)
            localize = session.declare_queryable(wire.localize_key(prefix), zenoh.handlers.FifoChannel(size))
            self._entities.append(localize)
            self._spawn(f"zenoh-query-localize{suffix}", self._localize_loop, localize.handler, "localize", sites, poll)
            for name, answer in answers.items():
                queryable = session.declare_queryable(f"{prefix}/{name}", zenoh.handlers.FifoChannel(size))
                self._entities.append(queryable)
                args = (queryable.handler, name, sites, poll, answer)
                self._spawn(f"zenoh-query-{name}{suffix}", self._query_loop, *args)
        self._token = session.liveliness().declare_token(wire.service_liveliness_key(p))

    def _spawn(self, name: str, target: Callable[..., None], *args: Any) -> None:
        thread = threading.Thread(target=target, args=args, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def close(self) -> None:
        """Undeclare everything, let workers drain and stop, join them, close the session. Idempotent."""
        with self._lock:
            self._closed = True
            self._shutdown()

    def _shutdown(self) -> None:
        if self._token is not None:
            _quietly(self._token.undeclare)
            self._token = None
        for entity in self._entities:
            _quietly(entity.undeclare)  # closes its channel: the worker drains it, then recv raises
        self._entities.clear()
        for thread in self._threads:
            thread.join(JOIN_TIMEOUT_S)
            if thread.is_alive():
                log.error("zenoh: worker %s did not stop within %.0f s", thread.name, JOIN_TIMEOUT_S)
        self._threads.clear()
        self.ingest.close()
        if self._session is not None:
            _quietly(self._session.close)
            self._session = None

    def __enter__(self) -> ZenohNode:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # workers -------------------------------------------------------------------------

    def _ingest_loop(self, channel: zenoh.handlers.Handler[zenoh.Sample]) -> None:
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

    def _engine_of(self, site: str | None) -> Engine:
        """The engine of a key's site; a sample or query on an unknown site is refused (reason ``unknown_site``)."""
        try:
            return self._sites.get(site)
        except NotFoundError as e:
            raise RejectedInputError("unknown_site", e.message, field="site", status=404) from None

    def _put_estimate(self, key: str, body: bytes) -> None:
        """Put an estimate (dropped, not queued, when the network is congested: it is only useful while fresh)."""
        session = self._session
        if session is None:
            return
        try:
            session.put(key, body, encoding=JSON, congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError as e:
            log.debug("zenoh: estimate on %s not put: %s", key, e)

    def _drop(self, key: str, rejected: RejectedInputError) -> None:
        self._telemetry.count_bad_sample(SOURCE, rejected.reason)
        self._log_drop(key, rejected)

    def _liveliness_loop(self, channel: zenoh.handlers.Handler[zenoh.Sample]) -> None:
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
                engine = self._engine_of(wire.site_from_key(key, self._prefix))
                engine.set_robot_alive(robot_id, sample.kind == zenoh.SampleKind.PUT)
            except RejectedInputError as r:
                log.warning("zenoh: ignoring liveliness token %s: %s", key, r)
            except Exception:
                log.exception("zenoh: set_robot_alive(%s) failed", robot_id)

    def _query_loop(
        self,
        channel: zenoh.handlers.Handler[zenoh.Query],
        name: str,
        sites: bool,
        poll: bool,
        answer: Callable[[Engine, bytes | None], BaseModel],
    ) -> None:
        """Answer each query of the ``name`` queryable (the default site's, or with ``sites`` every site's) with
        ``answer(its site's engine, payload)`` as JSON, or ``reply_err`` with an ``ErrorReply``."""
        receiver = self._query_receiver(channel, poll)
        key = self._metric_key(name, sites)
        while True:
            try:
                (query,) = receiver.take(1)
            except zenoh.ZError:
                return
            started = time.perf_counter()
            target = self._target(query, name, sites)
            if isinstance(target, wire.ErrorReply):
                ok = send(query, target, query.key_expr)
            else:
                engine, reply_key = target
                ok = send(query, compute(partial(answer, engine, payload(query))), reply_key)
            self._count(key, int(ok), int(not ok), started)

    def _target(self, query: zenoh.Query, name: str, sites: bool) -> tuple[Engine, zenoh.KeyExpr] | wire.ErrorReply:
        """The engine a query of a queryable (``name``: ``localize``...; ``sites``: the one on every site's keys,
        else the default site's) is for, and the key to answer on.

        ``P/name`` is the default site's and ``P/sites/S/name`` site S's, answered on that key; a wildcard get
        is answered on the key of the one site it names: the default site's queryable answers it on ``P/name``,
        the sites' on the site in it (``P/sites/lab/*``).  A key naming no single known site is refused.
        """
        if not sites:  # this queryable's key is the default site's: any query reaching it is for that site
            return self._sites.default, self._default_keys[name]
        key = query.key_expr
        text = str(key)
        if "*" not in text and "$" not in text:
            site = wire.site_from_key(text, self._prefix)
            if site is not None and text == f"{wire.site_prefix(site, self._prefix)}/{name}":
                try:
                    return self._engine_of(site), key
                except RejectedInputError as r:
                    return r.reply()
        else:
            site = wire.site_from_key(text, self._prefix)
            if site is not None and "*" not in site and "$" not in site:
                try:
                    return self._engine_of(site), zenoh.KeyExpr(f"{wire.site_prefix(site, self._prefix)}/{name}")
                except RejectedInputError as r:
                    return r.reply()
        return RejectedInputError("no_site", f"{text!r} names no single site", field="site", status=404).reply()

    def _localize_loop(self, channel: zenoh.handlers.Handler[zenoh.Query], name: str, sites: bool, poll: bool) -> None:
        """Answer localize queries; the ones already waiting in the channel are answered as a group.

        The worker takes up to :data:`LOCALIZE_COALESCE` waiting queries at once
        (one when it keeps up) and answers them in phases: parse all, answer the
        single queries of each site in one ``engine.localize_json`` call (one
        scoring pass over the same snapshot), then reply to each.  Every caller
        gets exactly its own answer, the same as alone, or its own reason
        (``reply_err``); a ``LocalizeBatch`` body is answered whole.  The group is
        counted in the metrics once, after its last reply.
        """
        receiver = self._query_receiver(channel, poll)
        key = self._metric_key(name, sites)
        while True:
            try:
                queries = receiver.take(LOCALIZE_COALESCE)
            except zenoh.ZError:
                return
            started = time.perf_counter()
            try:
                ok = self._answer_localize(queries, name, sites)
            except Exception:  # a bug must not stop the worker; unanswered queries end empty when dropped
                log.exception("zenoh: localize group of %d queries failed", len(queries))
                continue
            self._count(key, ok, len(queries) - ok, started)

    def _query_receiver(self, channel: zenoh.handlers.Handler[zenoh.Query], poll: bool) -> PollingReceiver[zenoh.Query]:
        """A query worker's receiver: with ``poll`` it polls ``settings.query_poll_us`` before blocking (see
        channel_poll), else it blocks at once."""
        return PollingReceiver(channel, self._settings.query_poll_us / 1e6 if poll else 0.0)

    def _metric_key(self, name: str, sites: bool) -> str:
        """The ``key`` label a queryable's queries are counted under: ``P/name``, or ``P/sites/*/name``."""
        return f"{wire.site_prefix('*', self._prefix) if sites else self._prefix}/{name}"

    def _answer_localize(self, queries: list[zenoh.Query], name: str, sites: bool) -> int:
        """Parse every query, answer the single ones of each site together, reply to each; the count of ok answers.
        Plain loops (no comprehension or generator): this runs once per group on the hot path."""
        answers: list[bytes | wire.ErrorReply] = []
        reply_keys: list[zenoh.KeyExpr] = []
        singles: dict[Engine, tuple[list[int], list[wire.LocalizeQuery]]] = {}  # per site: where, what
        for query in queries:
            target = self._target(query, name, sites)
            if isinstance(target, wire.ErrorReply):
                answers.append(target)
                reply_keys.append(query.key_expr)
                continue
            engine, reply_key = target
            reply_keys.append(reply_key)
            request = _read_localize(query)
            if isinstance(request, wire.LocalizeQuery):
                where, requests = singles.setdefault(engine, ([], []))
                where.append(len(answers))
                requests.append(request)
                answers.append(b"")  # filled in below
            elif isinstance(request, wire.LocalizeBatch):
                answers.append(compute(partial(_batch, engine, request)))
            else:
                answers.append(request)
        for engine, (where, requests) in singles.items():
            for i, body in zip(where, _localize(engine, requests), strict=True):
                answers[i] = body
        ok = 0
        for query, answer, reply_key in zip(queries, answers, reply_keys, strict=True):
            ok += send(query, answer, reply_key)
        return ok

    def _count(self, key: str, ok: int, failed: int, started: float) -> None:
        """Count ``ok`` answers and ``failed`` ones (``reply_err``) on ``key``, each taking the time since ``started``.

        Never raises.  Called after the group's last reply: a scrape may see a
        query's answer before its count.
        """
        try:
            seconds = time.perf_counter() - started
            telemetry = self._telemetry
            if ok:
                telemetry.observe_queries(key, True, seconds, ok)
            if failed:
                telemetry.observe_queries(key, False, seconds, failed)
        except Exception:
            log.exception("zenoh: telemetry for %s failed", key)

    # answers -------------------------------------------------------------------------

    @staticmethod
    def _answer_distance(engine: Engine, payload: bytes | None) -> BaseModel:
        return engine.distance(validate(wire.DistanceQuery, load_json(payload)))

    @staticmethod
    def _answer_models(engine: Engine, payload: bytes | None) -> BaseModel:
        return engine.list_models()


def _batch(engine: Engine, request: wire.LocalizeBatch) -> bytes:
    """A ``LocalizeBatch``'s reply body: every estimate, or the first query's error."""
    return batch_json(engine.localize_json(request.queries))


def _localize(engine: Engine, requests: list[wire.LocalizeQuery]) -> list[bytes | wire.ErrorReply]:
    """``engine.localize_json`` as reply bodies; never raises (a bug answers each query 500)."""
    try:
        bodies = engine.localize_json(requests)
    except BearlocError as e:  # no model yet: the same reason for every one
        return [from_bearloc(e, "rejected").reply()] * len(requests)
    except Exception:
        log.exception("zenoh: localize of %d queries failed", len(requests))
        return [INTERNAL_ERROR] * len(requests)
    answers: list[bytes | wire.ErrorReply] = []
    for body in bodies:
        answers.append(body if isinstance(body, bytes) else from_bearloc(body, "rejected").reply())
    return answers


def _read_localize(query: zenoh.Query) -> wire.LocalizeQuery | wire.LocalizeBatch | wire.ErrorReply:
    """The request in a localize query's payload, or the reply that refuses it.  Never raises: a bug reading it
    is logged and answered 500 (:data:`INTERNAL_ERROR`), the rest of its group as ever."""
    try:
        return read_localize(payload(query))
    except RejectedInputError as r:
        return r.reply()
    except Exception:
        log.exception("zenoh: reading a localize query failed")
        return INTERNAL_ERROR


def _quietly(fn: Callable[[], object]) -> None:
    """Call ``fn``, logging instead of raising (used while tearing down)."""
    try:
        fn()
    except Exception as e:
        log.debug("zenoh: ignoring error during close: %s", e)
