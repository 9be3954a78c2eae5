"""Replica mode: several services on one PostgreSQL database, each site live on exactly one of them.

Ownership (:class:`Cluster`): one thread per replica ticks every
``cluster.renew_s``: it re-reads the site registry, renews the leases of the
sites it owns and claims free or expired ones (:mod:`service.leases`, the
database's clock), up to its fair share (sites / live replicas; a replica over
its share hands one site back per tick, so replicas started one after the
other end up balanced).  Taking a site opens its engine from the store (active
model, online statistics, robots, retraining) and then declares its exact zenoh
keys and the owner token ``P/sites/{site}/owner/{replica}``; losing it undeclares
them and closes the engine.  Fencing: a site is dropped when its lease's local
deadline (the monotonic time before the last successful renewal + ``lease_s`` -
a margin) passes, checked by a thread of its own, so a replica cut off from the
database stops serving before another can claim the lease.  A clean shutdown
deletes its leases, so another replica takes over at once.

Each replica declares ``P/cluster/replicas/{id}`` and watches the owner and
replica tokens (liveliness, with history): :meth:`Cluster.owner_of` is a site's
live owner, which REST forwarding (:mod:`service.api.forwarding`) asks over
``get P/sites/{site}/rest`` (:meth:`Cluster.forward`).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import psycopg
import zenoh

from service import wire
from service.leases import Lease, Leases
from service.settings import Settings
from service.store.errors import StoreUnavailableError
from service.zenoh_node import ZenohNode
from service.zenoh_replies import send
from service.zenoh_workers import Endpoints

if TYPE_CHECKING:
    from service.sites import Sites

log = logging.getLogger("bearloc.cluster")

#: how long a forwarded REST request may take at the owner (training can take a while), seconds
FORWARD_TIMEOUT_S = 300.0
#: how often the fencing thread checks the leases' local deadlines, seconds
FENCE_EVERY_S = 0.05
#: a forwarded answer: status, headers, body
Answer = tuple[int, list[tuple[str, str]], bytes]


class Cluster:
    """This replica's ownership loop, fencing, view of the owners, and REST forwarding over zenoh."""

    def __init__(self, settings: Settings, sites: Sites, node: ZenohNode) -> None:
        c = settings.cluster
        assert c.replica_id is not None and settings.store.url is not None
        self.replica_id = c.replica_id
        self._lease_s, self._renew_s = c.lease_s, c.renew_s
        self._margin_s = min(0.5, c.lease_s / 4)
        self._sites = sites
        self._node = node
        self._prefix = settings.zenoh.prefix
        self._default = settings.default_site
        self._leases = Leases(settings.store.url.get_secret_value(), c.replica_id, c.lease_s)
        self._lock = threading.RLock()  # taking and losing sites, the deadlines
        self._deadlines: dict[str, float] = {}  # owned site -> local fencing deadline (monotonic)
        self._view = threading.Condition()
        self._owners: dict[str, set[str]] = {}  # site -> replicas holding its owner token
        self._replicas: set[str] = set()  # replicas holding their replica token
        self._seen: dict[str, Lease] = {}  # the lease table at the last tick
        #: why the last tick could not reach the database (``None`` after a tick that did): the no-owner 503 says it
        self.database_error: str | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._threads: list[threading.Thread] = []
        self._endpoints: Endpoints | None = None
        #: answers a forwarded REST query (set by the REST app once it runs: :meth:`attach`)
        self._rest: Callable[[zenoh.Query, zenoh.KeyExpr], None] | None = None

    # life cycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Create the lease table, declare this replica's token and watch the others', start the loops."""
        self._leases.ensure_table()
        session = self._node.session
        assert session is not None, "start the zenoh node first"
        ends = self._endpoints = Endpoints(session, 1000)
        owners = ends.liveliness_subscriber(wire.owner_wildcard(self._prefix))
        replicas = ends.liveliness_subscriber(wire.replica_key("*", self._prefix))
        ends.spawn("cluster-owners", self._watch, owners, True)
        ends.spawn("cluster-replicas", self._watch, replicas, False)
        ends.token(wire.replica_key(self.replica_id, self._prefix))
        for name, target in (("cluster-leases", self._loop), ("cluster-fence", self._fence)):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)

    def attach(self, rest: Callable[[zenoh.Query, zenoh.KeyExpr], None]) -> None:
        """Answer forwarded REST queries with ``rest(query, reply_key)`` (the app's replay, see forwarding)."""
        self._rest = rest

    def wake(self) -> None:
        """Tick now (a site was added)."""
        self._wake.set()

    def close(self) -> None:
        """Stop the loops, stop serving every owned site and delete its leases (another replica takes over)."""
        self._stop.set()
        self._wake.set()
        for thread in self._threads:
            thread.join(10)
        self._threads.clear()
        with self._lock:
            owned = list(self._deadlines)
            for site in owned:
                self._lose(site, "shutting down")
        try:
            self._leases.release(owned)
        except psycopg.Error as e:
            log.warning("cluster: could not release the leases of %s: %s", owned, e)
        self._leases.close()
        if self._endpoints is not None:
            self._endpoints.close()
            self._endpoints = None

    # the view -----------------------------------------------------------------------------

    def owner_of(self, site: str) -> str | None:
        """The replica holding ``site``'s owner token now, or ``None``."""
        with self._view:
            owners = self._owners.get(site)
            return min(owners) if owners else None

    def wait_owner(self, site: str, timeout_s: float) -> str | None:
        """:meth:`owner_of`, waiting up to ``timeout_s`` for one to appear."""
        end = time.monotonic() + timeout_s
        with self._view:
            while not self._owners.get(site):
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._view.wait(left)
            return min(self._owners[site])

    def lease_owner(self, site: str) -> str | None:
        """The replica named in ``site``'s lease at the last tick (alive or not), or ``None``."""
        lease = self._seen.get(site)
        return None if lease is None else lease.owner

    def _watch(self, channel: zenoh.handlers.Handler[zenoh.Sample], owners: bool) -> None:
        """Owner tokens (``P/sites/{site}/owner/{id}``) or replica tokens appearing and going."""
        while True:
            try:
                sample = channel.recv()
            except zenoh.ZError:
                return
            parts = str(sample.key_expr).split("/")
            alive = sample.kind == zenoh.SampleKind.PUT
            with self._view:
                if owners:
                    site, replica = wire.site_from_key(str(sample.key_expr), self._prefix), parts[-1]
                    if site is None:
                        continue
                    held = self._owners.setdefault(site, set())
                    held.add(replica) if alive else held.discard(replica)
                else:
                    self._replicas.add(parts[-1]) if alive else self._replicas.discard(parts[-1])
                self._view.notify_all()
            if not alive:
                self._wake.set()  # an owner gone: look at its leases now

    # ownership ----------------------------------------------------------------------------

    def _loop(self) -> None:
        self._stop.wait(min(self._renew_s, 0.3))  # the other replicas' tokens arrive first (history)
        while not self._stop.is_set():
            wait_s = self._renew_s
            try:
                wait_s = min(wait_s, self._tick())
                self.database_error = None
            except (psycopg.Error, StoreUnavailableError) as e:  # the leases' connection, or the registry's store
                reason = e.reason if isinstance(e, StoreUnavailableError) else str(e)
                self.database_error = " ".join(line.strip() for line in reason.splitlines() if line.strip())
                log.warning("cluster: the lease database does not answer: %s", self.database_error)
            except Exception:
                log.exception("cluster: lease tick failed")
            self._wake.wait(max(wait_s, 0.01))
            self._wake.clear()

    def _tick(self) -> float:
        """Renew, hand back, claim; how long until a foreign lease expires (the next tick comes no later)."""
        known = self._sites.reload()
        self._seen = leases = self._leases.all()
        for site in list(self._deadlines):
            started = time.monotonic()
            if site in known and self._leases.claim(site):
                with self._lock:
                    if site in self._deadlines:
                        self._deadlines[site] = started + self._lease_s - self._margin_s
            else:
                with self._lock:
                    self._lose(site, "its lease is held by another replica" if site in known else "it was removed")
        with self._view:
            replicas = len(self._replicas | {self.replica_id})
        share = math.ceil(len(known) / replicas)
        owned = sorted(self._deadlines, key=self._preference)
        if len(owned) > share:  # hand one back: a replica under its share claims it
            site = owned[-1]
            with self._lock:
                self._lose(site, f"handing it over ({len(owned)} sites, share {share})")
            self._leases.release([site])
        free = [s for s in known if s not in self._deadlines and (s not in leases or leases[s].left_s < 0)]
        for site in sorted(free, key=self._preference):
            if len(self._deadlines) >= share or self._stop.is_set():
                break
            started = time.monotonic()
            if self._leases.claim(site):
                self._take(site, started)
        foreign = [lease.left_s for s, lease in leases.items() if s in known and lease.owner != self.replica_id]
        return min([left + 0.02 for left in foreign if left > 0], default=self._renew_s)

    def _preference(self, site: str) -> str:
        """The order this replica prefers sites in (another replica's order differs: they spread out)."""
        return hashlib.sha256(f"{self.replica_id}/{site}".encode()).hexdigest()

    def _take(self, site: str, claimed_at: float) -> None:
        try:
            self._sites.take(site)
            with self._lock:  # the fence drops it once its deadline passes: not before its keys are declared
                self._deadlines[site] = claimed_at + self._lease_s - self._margin_s
                self._node.serve_site(site, default=site == self._default, owner=self.replica_id, rest=self._on_rest)
        except Exception:
            log.exception("cluster: taking site %r failed", site)
            with self._lock:
                self._lose(site, "taking it failed")
            try:
                self._leases.release([site])
            except psycopg.Error as e:
                log.warning("cluster: could not release the lease of %r: %s", site, e)
            return
        log.info("cluster: replica %s serves site %r", self.replica_id, site)

    def _lose(self, site: str, why: str) -> None:
        """Stop serving ``site`` (its zenoh keys first, then its engine); the caller holds the lock."""
        self._deadlines.pop(site, None)
        self._node.drop_site(site)
        self._sites.release(site)
        log.info("cluster: replica %s no longer serves site %r: %s", self.replica_id, site, why)

    def _fence(self) -> None:
        """Drop every site whose lease may have expired without a renewal (the database did not answer)."""
        while not self._stop.wait(FENCE_EVERY_S):
            now = time.monotonic()
            with self._lock:
                for site, deadline in list(self._deadlines.items()):
                    if now > deadline:
                        self._lose(site, "its lease was not renewed in time")

    # forwarding ---------------------------------------------------------------------------

    def _on_rest(self, query: zenoh.Query) -> None:
        site = wire.site_from_key(str(query.key_expr), self._prefix)
        rest = self._rest
        if rest is None or site is None:
            send(query, wire.ErrorReply(error="this replica's REST app is not running", status=503), query.key_expr)
            return
        rest(query, zenoh.KeyExpr(wire.rest_key(site, self._prefix)))

    def forward(self, site: str, request: bytes, body: bytes) -> Answer | None:
        """Ask ``site``'s owner to answer a REST request (``request``: the JSON header of forwarding); its answer,
        or ``None`` when no owner answered."""
        session = self._node.session
        if session is None:
            return None
        replies = session.get(
            wire.rest_key(site, self._prefix), payload=body, attachment=request, timeout=FORWARD_TIMEOUT_S
        )
        for reply in replies:
            if reply.ok is None or reply.ok.attachment is None:
                continue
            meta = json.loads(reply.ok.attachment.to_bytes())
            return int(meta["status"]), [(str(k), str(v)) for k, v in meta["headers"]], reply.ok.payload.to_bytes()
        return None
