"""The zenoh node's localize queryables: one exact key per site, all drained by one worker.

Every site's localize key is declared on its own: ``P/localize`` for the default
site and ``P/sites/{site}/localize`` for every site (the default one too), when
the node starts and whenever a site is added or removed
(:meth:`LocalizeQueryables.sync`).  A query routes to an exact-key queryable
faster than to a wildcard one (``P/**/localize`` measured 0.67 / 0.55 / 0.56 of
the echo at 4 / 16 / 64 in flight against 0.73 / 0.73 / 0.76 for exact keys,
``bench.service_zenoh``), and a queryable's channel holds one site's queries
only, so nothing has to be read from the key to know whose they are.

One worker takes from every key's channel in turn.  It sees the combined stream
of all the sites, so it keeps polling (``try_recv``, yielding the CPU between
rounds) while any site is busy: a worker woken from sleep answers far slower on
a VM (:mod:`service.channel_poll`), and a worker per site would see a sparse
stream each and pay a wake-up per query.  No call blocks on several channels at
once, so when no query came for ``poll_s`` the worker naps between rounds,
:data:`NAP_MIN_S` doubling up to :data:`NAP_MAX_S`: an idle service wakes about
1,000 times a second (a few percent of a core), and a query that comes after a
quiet spell waits at most :data:`NAP_MAX_S` (1 ms) more.  (A worker blocking on each channel beside one poller
was tried and measured slower: each query then also wakes the blocked worker.)

Each take is a group (up to :data:`LOCALIZE_COALESCE` waiting queries of one
site): the single queries go to the site's engine in one ``localize_json`` call,
a batch body is answered whole, and every query gets its own answer or
``reply_err``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any

import zenoh

from service import wire
from service.core.errors import BearlocError
from service.localize import batch_json
from service.zenoh_decode import RejectedInputError, read_localize
from service.zenoh_replies import INTERNAL_ERROR, compute, from_bearloc, payload, send

if TYPE_CHECKING:
    from service.engine import Engine
    from service.sites import Sites

log = logging.getLogger("bearloc.zenoh")

#: most waiting localize queries taken and answered as one group (scored together: ``engine.localize_json``)
LOCALIZE_COALESCE = 64
#: the worker's first and longest nap between rounds once no query came for ``poll_s``, seconds
NAP_MIN_S = 50e-6
NAP_MAX_S = 1e-3

#: ``count(label, ok, failed, started)``: the node's telemetry of a group's answers
Count = Callable[[str, int, int, float], None]


@dataclass(frozen=True)
class SiteKey:
    """One declared localize key: its site, the key (answers go out on it), its text (the count label), the
    queryable and its channel.

    The worker holds the channel taken at declaration, never ``queryable.handler`` later: pyo3 refuses that
    while another thread undeclares the queryable, and an undeclared queryable has no handler to give.
    """

    site: str
    key: zenoh.KeyExpr
    text: str
    queryable: Any  # zenoh.Queryable[zenoh.handlers.Handler[zenoh.Query]]
    channel: zenoh.handlers.Handler[zenoh.Query]


class LocalizeQueryables:
    """The localize keys of every site and the one worker that answers them.

    Args:
        session: the node's open session.
        prefix: the key prefix (``settings.prefix``).
        sites: the sites served (:meth:`sync` declares the keys of those not declared yet).
        queue_size: capacity of each key's channel.
        poll_s: how long the worker keeps polling after the last query before it naps, seconds.
        count: counts each group's answers (see :data:`Count`).
    """

    def __init__(
        self, session: zenoh.Session, prefix: str, sites: Sites, queue_size: int, poll_s: float, count: Count
    ) -> None:
        self._session = session
        self._prefix = prefix
        self._sites = sites
        self._size = queue_size
        self._poll_s = poll_s
        self._count = count
        self._lock = threading.Lock()  # declaring and undeclaring; the worker reads the tuple without it
        self._keys: tuple[SiteKey, ...] = ()  # declared keys, and undeclared ones until their channel is drained
        self._live: frozenset[str] = frozenset()  # the texts of the declared ones
        self._thread: threading.Thread | None = None
        self._closed = False

    def sync(self) -> None:
        """Declare the keys of every site not declared yet and undeclare those of removed sites (their queries
        still waiting are answered); starts the worker the first time."""
        with self._lock:
            if self._closed:
                return
            default = self._sites.default.site.id
            wanted = {wire.localize_key(wire.site_prefix(s, self._prefix)): s for s in self._sites.ids()}
            wanted[wire.localize_key(self._prefix)] = default
            keys = list(self._keys)
            for entry in keys:
                if entry.text in self._live and wanted.get(entry.text) != entry.site:
                    _undeclare(entry)  # the worker drains its channel, then drops it
            live = {k.text for k in keys if k.text in self._live and wanted.get(k.text) == k.site}
            for text, site in wanted.items():
                if text not in live:
                    queryable = self._session.declare_queryable(text, zenoh.handlers.FifoChannel(self._size))
                    keys.append(SiteKey(site, zenoh.KeyExpr(text), text, queryable, queryable.handler))
                    live.add(text)
            self._keys, self._live = tuple(keys), frozenset(live)
            if self._thread is None:
                self._thread = threading.Thread(target=self._loop, name="zenoh-query-localize", daemon=True)
                self._thread.start()

    def close(self, join_timeout_s: float) -> None:
        """Undeclare every key, let the worker answer what their channels hold, then join it."""
        with self._lock:
            self._closed = True
            for entry in self._keys:
                _undeclare(entry)
            self._live = frozenset()
        if self._thread is not None:
            self._thread.join(join_timeout_s)
            if self._thread.is_alive():
                log.error("zenoh: worker %s did not stop within %.0f s", self._thread.name, join_timeout_s)
            self._thread = None

    # the worker -------------------------------------------------------------------------

    def _loop(self) -> None:
        """Take what waits in each key's channel in turn and answer it; poll while queries keep coming within
        ``poll_s``, then nap between rounds; stop once closed and a round finds every channel empty."""
        poll_s = self._poll_s
        sched_yield: Callable[[], None] = getattr(os, "sched_yield", _no_yield)
        last = time.perf_counter()
        nap = 0.0
        while True:
            keys, live = self._keys, self._live
            found = False
            drained: list[SiteKey] = []
            for entry in keys:
                queries = _waiting(entry.channel, LOCALIZE_COALESCE)
                if queries:
                    found = True
                    self._answer_group(entry, queries)
                elif entry.text not in live:  # undeclared (no new queries reach it) and now empty
                    drained.append(entry)
            if drained:
                self._forget(drained)
            if self._closed and not found:
                return
            if found:
                last, nap = time.perf_counter(), 0.0
            elif time.perf_counter() - last < poll_s:
                sched_yield()
            else:
                nap = min(max(2.0 * nap, NAP_MIN_S), NAP_MAX_S)
                time.sleep(nap)

    def _forget(self, drained: list[SiteKey]) -> None:
        """Drop undeclared keys whose channel the worker found empty."""
        with self._lock:
            self._keys = tuple(k for k in self._keys if k not in drained)

    def _answer_group(self, entry: SiteKey, queries: list[zenoh.Query]) -> None:
        """Answer a group taken from ``entry``'s channel and count it; never raises (a bug is logged)."""
        started = time.perf_counter()
        try:
            engine = self._sites.get(entry.site)
        except BearlocError:  # removed meanwhile
            refusal = RejectedInputError("unknown_site", f"site {entry.site!r} is not served", field="site", status=404)
            for query in queries:
                send(query, refusal.reply(), entry.key)
            self._count(entry.text, 0, len(queries), started)
            return
        try:
            ok = answer_localize(engine, queries, entry.key)
        except Exception:  # a bug must not stop the worker; unanswered queries end empty when dropped
            log.exception("zenoh: localize group of %d queries failed", len(queries))
            return
        self._count(entry.text, ok, len(queries) - ok, started)


def answer_localize(engine: Engine, queries: list[zenoh.Query], key: zenoh.KeyExpr) -> int:
    """Parse every query, answer the single ones together in one ``engine.localize_json`` call, reply to each
    on ``key``; the number answered without error.  Plain loops: this runs once per group on the hot path."""
    answers: list[bytes | wire.ErrorReply] = []
    where: list[int] = []
    requests: list[wire.LocalizeQuery] = []
    for query in queries:
        request = _read_localize(query)
        if isinstance(request, wire.LocalizeQuery):
            where.append(len(answers))
            requests.append(request)
            answers.append(b"")  # filled in below
        elif isinstance(request, wire.LocalizeBatch):
            answers.append(compute(partial(_batch, engine, request)))
        else:
            answers.append(request)
    if requests:
        for i, body in zip(where, _localize(engine, requests), strict=True):
            answers[i] = body
    ok = 0
    for query, answer in zip(queries, answers, strict=True):
        ok += send(query, answer, key)
    return ok


def _waiting(channel: zenoh.handlers.Handler[zenoh.Query], limit: int) -> list[zenoh.Query]:
    """Up to ``limit`` queries already waiting in ``channel`` (none once it is closed and drained)."""
    out: list[zenoh.Query] = []
    try:
        while len(out) < limit:
            query = channel.try_recv()
            if query is None:
                break
            out.append(query)
    except zenoh.ZError:
        pass  # closed and drained
    return out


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


def _undeclare(entry: SiteKey) -> None:
    try:
        entry.queryable.undeclare()
    except Exception as e:
        log.debug("zenoh: ignoring error while undeclaring %s: %s", entry.text, e)


def _no_yield() -> None:
    """Stand-in where ``os.sched_yield`` does not exist."""
