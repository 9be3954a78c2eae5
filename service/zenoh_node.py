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
threads take from it, do the work and answer; query workers poll their channel
for ``settings.query_poll_us`` before they block on ``handler.recv()``
(:mod:`service.channel_poll`: a worker woken from sleep answers far slower on
a VM), the ingest worker blocks at once.  A full observation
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
from service.core.errors import NotFoundError
from service.settings import ZenohSettings
from service.zenoh_config import build_config, config_dict, redacted
from service.zenoh_decode import RejectedInputError, load_json, validate
from service.zenoh_ingest import SOURCE, Ingest
from service.zenoh_localize import LocalizeQueryables
from service.zenoh_replies import JSON, DropLog, compute, payload, send_each

if TYPE_CHECKING:
    from types import TracebackType

    from service.engine import Engine
    from service.sites import Sites

log = logging.getLogger("bearloc.zenoh")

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
        self._localize: LocalizeQueryables | None = None
        self._closed = False
        self._log_drop = DropLog()
        #: each default-site key expression (P/localize...) and its text, made once (its answers go on it)
        self._default_texts = {name: f"{self._prefix}/{name}" for name in ("localize", "distance", "models")}
        self._default_keys = {name: zenoh.KeyExpr(text) for name, text in self._default_texts.items()}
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
        # localize: every site's own exact key, a blocking worker on each and one poller (zenoh_localize);
        # distance and models, which no robot asks at a high rate: one queryable on every site's key (P/**/name)
        self._localize = LocalizeQueryables(
            session, p, self._sites, size, self._settings.query_poll_us / 1e6, self._count
        )
        self._localize.sync()
        self._sites.add_change_listener(self._localize.sync)
        for name, answer in answers.items():
            queryable = session.declare_queryable(self._every_site_key(name), zenoh.handlers.FifoChannel(size))
            self._entities.append(queryable)
            self._spawn(f"zenoh-query-{name}", self._query_loop, queryable.handler, name, answer)
        self._token = session.liveliness().declare_token(wire.service_liveliness_key(p))

    def _every_site_key(self, name: str) -> str:
        """The key expression of every site's ``name`` queryable: ``P/**/name`` (``**`` matches no chunk too)."""
        return f"{self._prefix}/**/{name}"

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
        if self._localize is not None:
            self._sites.remove_change_listener(self._localize.sync)
            self._localize.close(JOIN_TIMEOUT_S)
            self._localize = None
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
        answer: Callable[[Engine, bytes | None], BaseModel],
    ) -> None:
        """Answer each query of the ``name`` queryable with ``answer(its site's engine, payload)`` as JSON, or
        ``reply_err`` with an ``ErrorReply``: once for each site key it covers (see :meth:`_targets`)."""
        receiver = self._query_receiver(channel)
        refused = self._every_site_key(name)
        while True:
            try:
                (query,) = receiver.take(1)
            except zenoh.ZError:
                return
            started = time.perf_counter()
            targets = self._targets(query, name)
            if isinstance(targets, wire.ErrorReply):
                self._count(refused, 0, int(not send_each(query, [(targets, query.key_expr)])), started)
                continue
            body = payload(query)
            replies = [(compute(partial(answer, engine, body)), key) for engine, key, _ in targets]
            send_each(query, replies)
            for (reply, _), (_, _, label) in zip(replies, targets, strict=True):
                ok = isinstance(reply, bytes)
                self._count(label, int(ok), int(not ok), started)

    def _targets(self, query: zenoh.Query, name: str) -> list[tuple[Engine, zenoh.KeyExpr, str]] | wire.ErrorReply:
        """Whom a query of the ``name`` queryable (``distance``, ``models``) is for: per site key it covers, the
        site's engine, the key (its answer goes out on it) and the key's text (its count label).

        ``P/name`` is the default site's and ``P/sites/S/name`` site S's (the default site has both); any other
        key without a wildcard is refused.  A wildcard get covers every such key it intersects, as it reaches
        every localize queryable it intersects (``P/*``: the default site's; ``P/sites/*/models``: every
        site's); one that covers none is refused, like a key of an unknown site (404, field ``site``).
        """
        key = query.key_expr
        text = str(key)
        if text == self._default_texts[name]:
            return [(self._sites.default, key, text)]
        if "*" not in text and "$" not in text:
            site = wire.site_from_key(text, self._prefix)
            if site is not None and text == f"{wire.site_prefix(site, self._prefix)}/{name}":
                try:
                    return [(self._engine_of(site), key, text)]
                except RejectedInputError as r:
                    return r.reply()
            return RejectedInputError(
                "no_site", f"{text!r} is not a {name} key of any site", field="site", status=404
            ).reply()
        covered = [(self._sites.default, self._default_keys[name])] if key.intersects(self._default_keys[name]) else []
        for engine in self._sites:
            site_key = zenoh.KeyExpr(f"{wire.site_prefix(engine.site.id, self._prefix)}/{name}")
            if key.intersects(site_key):
                covered.append((engine, site_key))
        if not covered:
            refusal = RejectedInputError("no_site", f"{text!r} covers no site's {name} key", field="site", status=404)
            return refusal.reply()
        return [(engine, k, str(k)) for engine, k in covered]

    def _query_receiver(self, channel: zenoh.handlers.Handler[zenoh.Query]) -> PollingReceiver[zenoh.Query]:
        """A query worker's receiver: it polls ``settings.query_poll_us`` before blocking (see channel_poll)."""
        return PollingReceiver(channel, self._settings.query_poll_us / 1e6)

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


def _quietly(fn: Callable[[], object]) -> None:
    """Call ``fn``, logging instead of raising (used while tearing down)."""
    try:
        fn()
    except Exception as e:
        log.debug("zenoh: ignoring error during close: %s", e)
