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

Two layouts share the same worker loops (:mod:`service.zenoh_workers`): in one
process serving every site (the default) the node declares the wildcard
entities above (and ``P/sites/*/...`` for every site); in replica mode
(``cluster.replica_id``, :mod:`service.cluster`) it declares only the service
token at start, and :meth:`ZenohNode.serve_site` declares the EXACT keys of one
owned site (its ``P/sites/{site}/...`` keys, the default site's legacy keys too,
its ``P/sites/{site}/rest`` queryable and its owner token), so that zenoh routes
each site's samples and queries to its owner alone.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import TYPE_CHECKING, Any

import zenoh

from service import wire
from service.core.errors import BearlocError
from service.localize import batch_json
from service.settings import ZenohSettings
from service.zenoh_config import build_config, config_dict, redacted
from service.zenoh_decode import RejectedInputError, read_localize
from service.zenoh_ingest import SOURCE, Ingest
from service.zenoh_replies import INTERNAL_ERROR, JSON, DropLog, compute, from_bearloc, payload, send
from service.zenoh_workers import ANSWERS, Endpoints, Scope, Workers, quietly

if TYPE_CHECKING:
    from types import TracebackType

    from service.engine import Engine
    from service.sites import Sites

log = logging.getLogger("bearloc.zenoh")

#: most waiting localize queries the worker answers as one group (scored together: ``engine.localize_json``)
LOCALIZE_COALESCE = 64


# -- the node ------------------------------------------------------------------------------


class ZenohNode:
    """The service's zenoh session and its worker threads.

    ``start()`` opens the session and declares everything (in replica mode: the
    service token; each owned site's keys come with :meth:`serve_site`);
    ``close()`` undeclares, lets the workers drain their channels, joins them and
    closes the session.  Both are idempotent; the node is also a context manager.
    A closed node cannot be started again (build a new one).
    """

    def __init__(self, settings: ZenohSettings, sites: Sites, *, replica: bool = False) -> None:
        self._settings = settings
        self._sites = sites
        self._telemetry = sites.telemetry
        self._prefix = settings.prefix
        self._replica = replica
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._endpoints: Endpoints | None = None  # the wildcard layout's entities, or the service token alone
        self._site_endpoints: dict[str, Endpoints] = {}  # replica mode: each owned site's
        self._closed = False
        self._log_drop = DropLog()
        #: decodes, stores and answers the observation samples (its store pool lives while the workers do)
        self.ingest = Ingest(sites, self._prefix, self._engine_of, self._drop, self._put_estimate)
        self._workers = _LocalizeWorkers(settings, sites, self.ingest)

    @property
    def session(self) -> zenoh.Session | None:
        """The open session (``None`` before start and after close)."""
        return self._session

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
                self.ingest.start()
                self._endpoints = Endpoints(session, self._settings.queue_size)
                if not self._replica:
                    self._declare_every_site(self._endpoints)
                self._endpoints.token(wire.service_liveliness_key(self._prefix))
            except BaseException:
                self._shutdown()
                raise
            return self

    def _declare_every_site(self, ends: Endpoints) -> None:
        """The single-process layout: wildcard subscribers for every site's keys, and per kind a queryable on the
        default site's own key (``P/localize``: an exact key routes a query about 15 % faster than a wildcard,
        bench.service_zenoh) whose worker polls, and one on every site's (``P/sites/*/...``) whose worker blocks at
        once (two polling workers would spin against each other on two cores)."""
        w, p = self._workers, self._prefix
        every = f"{p}/**"  # the default site's keys and every site's (under {p}/sites/{site}/)
        observations = ends.subscriber(wire.observation_wildcard(every))
        robots = ends.liveliness_subscriber(wire.robot_liveliness_wildcard(every))
        for i in range(self._settings.workers):
            ends.spawn(f"zenoh-ingest-{i}", w.ingest_loop, observations)
        ends.spawn("zenoh-liveliness", w.liveliness_loop, robots)
        for prefix, scope in ((p, (None, None)), (wire.site_prefix("*", p), None)):
            self._declare_queryables(ends, prefix, scope, "" if scope else "-sites")

    def _declare_queryables(self, ends: Endpoints, prefix: str, scope: Any, suffix: str) -> None:
        """``localize``, ``distance`` and ``models`` under ``prefix``; ``scope`` ``(site, None)`` names the one site
        they answer for (on their own keys), ``None`` is every site's wildcard; the default site's poll."""
        w = self._workers
        poll = scope is not None and scope[0] is None
        for name in ("localize", *ANSWERS):
            handler = ends.queryable(f"{prefix}/{name}")
            own: Scope = None if scope is None else (scope[0], zenoh.KeyExpr(f"{prefix}/{name}"))
            if name == "localize":
                ends.spawn(f"zenoh-query-localize{suffix}", w.localize_loop, handler, name, own, poll)
            else:
                ends.spawn(f"zenoh-query-{name}{suffix}", w.query_loop, handler, name, own, poll, ANSWERS[name])

    # replica mode: one owned site's keys ------------------------------------------------

    def serve_site(self, site: str, *, default: bool, owner: str, rest: Callable[[zenoh.Query], None]) -> None:
        """Declare the exact keys of ``site`` (and, when it is the ``default`` site, its legacy keys without
        ``sites/``), the ``P/sites/{site}/rest`` queryable whose queries go to ``rest`` (on a worker thread; it
        must not block long), then the owner token ``P/sites/{site}/owner/{owner}``."""
        with self._lock:
            session = self._session
            if session is None or site in self._site_endpoints:
                return
            w, sp = self._workers, wire.site_prefix(site, self._prefix)
            ends = Endpoints(session, self._settings.queue_size)
            try:
                families = [(sp, site, f"-{site}")] + ([(self._prefix, None, "")] if default else [])
                for prefix, scope_site, suffix in families:
                    observations = ends.subscriber(wire.observation_wildcard(prefix))
                    for i in range(self._settings.workers):
                        ends.spawn(f"zenoh-ingest{suffix}-{i}", w.ingest_loop, observations)
                    robots = ends.liveliness_subscriber(wire.robot_liveliness_wildcard(prefix))
                    ends.spawn(f"zenoh-liveliness{suffix}", w.liveliness_loop, robots)
                    self._declare_queryables(ends, prefix, (scope_site, None), suffix)
                ends.spawn(f"zenoh-rest-{site}", _rest_loop, ends.queryable(wire.rest_key(site, self._prefix)), rest)
                ends.token(wire.owner_key(site, owner, self._prefix))
            except BaseException:
                ends.close()
                raise
            self._site_endpoints[site] = ends

    def drop_site(self, site: str) -> None:
        """Undeclare a site's keys and owner token (its workers finish what their channels hold)."""
        with self._lock:
            ends = self._site_endpoints.pop(site, None)
        if ends is not None:
            ends.close()

    def close(self) -> None:
        """Undeclare everything, let workers drain and stop, join them, close the session. Idempotent."""
        with self._lock:
            self._closed = True
            self._shutdown()

    def _shutdown(self) -> None:
        for ends in [*self._site_endpoints.values(), *([self._endpoints] if self._endpoints else [])]:
            ends.close()
        self._site_endpoints.clear()
        self._endpoints = None
        self.ingest.close()
        if self._session is not None:
            quietly(self._session.close)
            self._session = None

    def __enter__(self) -> ZenohNode:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # what the ingest calls --------------------------------------------------------------

    def _engine_of(self, site: str | None) -> Engine:
        return self._workers.engine_of(site)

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


def _rest_loop(channel: zenoh.handlers.Handler[zenoh.Query], rest: Callable[[zenoh.Query], None]) -> None:
    """Hand each forwarded REST request to ``rest`` (it answers it later, from the event loop)."""
    while True:
        try:
            query = channel.recv()
        except zenoh.ZError:
            return
        try:
            rest(query)
        except Exception:
            log.exception("zenoh: a forwarded REST request failed")
            send(query, INTERNAL_ERROR, query.key_expr)


# -- localize: the one hot path -------------------------------------------------------------


class _LocalizeWorkers(Workers):
    """:class:`Workers` and the localize loop (its queries of one group are scored together)."""

    def localize_loop(self, channel: zenoh.handlers.Handler[zenoh.Query], name: str, scope: Scope, poll: bool) -> None:
        """Answer localize queries; the ones already waiting in the channel are answered as a group.

        The worker takes up to :data:`LOCALIZE_COALESCE` waiting queries at once
        (one when it keeps up) and answers them in phases: parse all, answer the
        single queries of each site in one ``engine.localize_json`` call (one
        scoring pass over the same snapshot), then reply to each.  Every caller
        gets exactly its own answer, the same as alone, or its own reason
        (``reply_err``); a ``LocalizeBatch`` body is answered whole.  The group is
        counted in the metrics once, after its last reply.
        """
        receiver = self.query_receiver(channel, poll)
        key = self.metric_key(name, scope)
        while True:
            try:
                queries = receiver.take(LOCALIZE_COALESCE)
            except zenoh.ZError:
                return
            started = time.perf_counter()
            try:
                ok = self._answer_localize(queries, name, scope)
            except Exception:  # a bug must not stop the worker; unanswered queries end empty when dropped
                log.exception("zenoh: localize group of %d queries failed", len(queries))
                continue
            self.count(key, ok, len(queries) - ok, started)

    def _answer_localize(self, queries: list[zenoh.Query], name: str, scope: Scope) -> int:
        """Parse every query, answer the single ones of each site together, reply to each; the count of ok answers.
        Plain loops (no comprehension or generator): this runs once per group on the hot path."""
        answers: list[bytes | wire.ErrorReply] = []
        reply_keys: list[zenoh.KeyExpr] = []
        singles: dict[Engine, tuple[list[int], list[wire.LocalizeQuery]]] = {}  # per site: where, what
        for query in queries:
            target = self.target(query, name, scope)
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
