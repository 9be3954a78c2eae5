"""The sites one service serves: each site's document, its own store and its own engine.

Sites are equals: each has its observations, model versions (numbered per
site), cell models, graph and SOM in its own store and is served by its own
:class:`~service.engine.Engine`, so training or posting to one site never
changes another's answers (and their writers never wait on each other).  The
site documents are registered in the main store, which also holds the data of
the shipped site ``paper``.  With SQLite (the default) the main store is the
file ``store.path`` and any other site's data lives in
``<store.path stem>.sites/<id>.db`` beside it.  With PostgreSQL (``store.url``)
everything is in that one database: the main store is the schema ``bearloc``,
any other site's data the schema ``site_<id>``
(:func:`service.store.postgres.site_schema`; always quoted as an identifier),
recorded in the registry where SQLite records the file; removing a site drops
its schema.

In replica mode (``cluster.replica_id``, :mod:`service.cluster`) every site's
document is known, but a site's engine is open only while this replica owns
it (:meth:`Sites.take`, :meth:`Sites.release`); :meth:`Sites.get` of a site
owned elsewhere is :class:`NotOwnedError` (503).

Where sites come from: the registry in the main store (sites added over REST
survive a restart), the ``sites`` setting and ``bearloc serve --site FILE``
(registered on first start; a different document under an id already
registered stops the service with what differs), and ``POST /sites``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from service.core.errors import BearlocError, InvalidInputError, NotFoundError, NotReadyError
from service.core.site import Site, load_site_file, paper_site
from service.engine import Engine, Listener
from service.settings import Settings
from service.store import Store
from service.telemetry import Telemetry

log = logging.getLogger(__name__)


class SiteConflictError(BearlocError):
    """Another document is registered under the same site id (409, naming what differs)."""

    status = 409


class NotOwnedError(BearlocError):
    """Replica mode: the site is served by another replica, or by none right now (503)."""

    status = 503


class Sites:
    """Every site of the service and its engine.

    Build it (opens the main store and every registered site's store), then
    :meth:`start` (loads each site's active model) and :meth:`close`.
    """

    def __init__(self, settings: Settings, telemetry: Telemetry) -> None:
        self.settings = settings
        self.telemetry = telemetry
        self.main = self._store("")
        self._lock = threading.Lock()  # adding and removing sites; reads take no lock (one dict reference)
        self._engines: dict[str, Engine] = {}
        self._documents: dict[str, Site] = {}  # every known site's document (replica mode: owned or not)
        self.replica = settings.cluster.replica_id is not None
        self._started = False
        self._listeners: list[Listener] = []
        try:
            self._open_registered()
            for configured in [paper_site(), *(_configured(entry) for entry in settings.sites)]:
                self._ensure(configured)
            if settings.default_site not in self._documents:
                raise NotFoundError(
                    f"default_site {settings.default_site!r} is not a site; sites: {sorted(self._documents)}",
                    field="default_site",
                )
        except BaseException:
            self.close()
            raise

    # -- life cycle -------------------------------------------------------------------------

    def start(self) -> None:
        """Start every site's engine (load its active model, start its publisher)."""
        for engine in list(self._engines.values()):
            engine.start()
        self._started = True

    def close(self) -> None:
        """Close every engine and store (safe to call twice)."""
        for engine in list(self._engines.values()):
            try:
                engine.close()
            finally:
                if engine.store is not self.main:
                    engine.store.close()
        self.main.close()
        self._started = False

    # -- lookup -----------------------------------------------------------------------------

    @property
    def default(self) -> Engine:
        """The engine of ``default_site`` (the routes and zenoh keys without a site)."""
        return self.get(self.settings.default_site)

    def get(self, site_id: str | None) -> Engine:
        """The engine of ``site_id`` (``None``: the default site); NotFoundError (404) naming an unknown one."""
        if site_id is None:
            return self.default
        engine = self._engines.get(site_id)
        if engine is None:
            if site_id in self._documents:
                raise NotOwnedError(f"site {site_id!r} is not served by this replica now", field="site")
            raise NotFoundError(f"unknown site {site_id!r}; sites: {sorted(self._documents)}", field="site")
        return engine

    def document(self, site_id: str) -> Site | None:
        """The document of a known site (owned or not), or ``None``."""
        return self._documents.get(site_id)

    def documents(self) -> list[Site]:
        """Every known site's document, in the order they were added (replica mode: owned or not)."""
        return list(self._documents.values())

    def owns(self, site_id: str) -> bool:
        """Whether this process serves ``site_id`` now (always, for a known site, outside replica mode)."""
        return site_id in self._engines

    def __iter__(self) -> Iterator[Engine]:
        return iter(list(self._engines.values()))

    def ids(self) -> list[str]:
        """Every served site's id, in the order the sites were added."""
        return list(self._engines)

    def add_listener(self, fn: Listener) -> None:
        """``engine.add_listener(fn)`` on every site's engine, now and for sites added later."""
        self._listeners.append(fn)
        for engine in self:
            engine.add_listener(fn)

    # -- adding and removing ----------------------------------------------------------------

    def add(self, site: Site) -> tuple[Site, bool]:
        """Serve ``site`` (registered in the store, its engine started): ``(document, True)`` when new,
        ``(document, False)`` when the same document is already there; SiteConflictError (409) naming what
        differs when another document has its id.  In replica mode the site is registered only: a replica
        claims it (:mod:`service.cluster`)."""
        with self._lock:
            existing = self._documents.get(site.id)
            if existing is not None:
                _check_same(existing, site)
                return existing, False
            self.main.require_writable()
            file = self._file_of(site.id)
            if self.replica:
                self.main.add_site(site.id, site.to_document(), file)
                self._documents = {**self._documents, site.id: site}
                return site, True
            self._remove_data(file)  # left by a removal that crashed before deleting it
            engine = self._open(site, file, publish=False)
            try:
                self.main.add_site(site.id, site.to_document(), file)
                if self._started:
                    engine.start()
            except BaseException:
                self._drop(engine)
                raise
            self._publish(engine)  # visible only once registered and started
            return engine.site, True

    def remove(self, site_id: str, *, purge: bool) -> None:
        """Stop serving ``site_id`` and forget it; its data is deleted.  NotReadyError (409) for the default
        site, the site kept in the main store, or one that holds observations unless ``purge``."""
        with self._lock:
            engine = self.get(site_id)
            if site_id == self.settings.default_site:
                raise NotReadyError(f"site {site_id!r} is the default site; it cannot be deleted", field="site")
            if engine.store is self.main:
                raise NotReadyError(f"site {site_id!r} keeps its data in the main store", field="site")
            n = engine.store.count_observations()
            if n and not purge:
                raise NotReadyError(
                    f"site {site_id!r} holds {n} observations; DELETE with ?purge=true to delete them too",
                    field="site",
                )
            self.main.delete_site(site_id)
            store = engine.store
            self._drop(engine)
            self._documents = {k: d for k, d in self._documents.items() if k != site_id}
            self._remove_data(store.schema if store.path is None else str(store.path))

    # -- replica mode -----------------------------------------------------------------------

    def reload(self) -> list[str]:
        """Re-read the registry (a site added or removed on another replica); every known site id.  A site this
        replica owns stays known until it is released."""
        registered = {site.id: site for site, _ in self._registered()}
        with self._lock:
            kept = {k: d for k, d in self._documents.items() if k in registered or k in self._engines}
            self._documents = {**kept, **{k: d for k, d in registered.items() if k not in kept}}
            return list(self._documents)

    def take(self, site_id: str) -> Engine:
        """Open and start the engine of a known site (its store, active model, online statistics, robots): this
        replica serves it from now on."""
        with self._lock:
            engine = self._engines.get(site_id)
            if engine is not None:
                return engine
            site = self._documents[site_id]
            file = "" if site_id == "paper" else self._file_of(site_id)
            engine = self._open(site, file, publish=False)
            try:
                engine.start()
            except BaseException:
                self._drop(engine)
                raise
            self._publish(engine)
            return engine

    def release(self, site_id: str) -> None:
        """Stop serving a site (close its engine and store); its document stays known."""
        with self._lock:
            engine = self._engines.get(site_id)
            if engine is not None:
                self._drop(engine)

    # -- internals --------------------------------------------------------------------------

    def _open_registered(self) -> None:
        for site, file in self._registered():
            self._documents[site.id] = site
            if not self.replica:
                self._open(site, file)

    def _registered(self) -> list[tuple[Site, str]]:
        """The registry's sites with valid documents, and where each one's data lives."""
        out = []
        for record in self.main.list_sites():
            try:
                out.append((Site.from_document(record.document), record.file))
            except InvalidInputError as exc:
                log.error("registered site %r has an invalid document and is not served: %s", record.site_id, exc)
        return out

    def _ensure(self, site: Site) -> None:
        """Serve a configured site: registered on first start, the same document on later ones."""
        existing = self._documents.get(site.id)
        if existing is not None:
            _check_same(existing, site)
            return
        file = "" if site.id == "paper" else self._file_of(site.id)  # the shipped site keeps its data in the main store
        self._documents[site.id] = site
        if not self.replica:
            self._open(site, file)
        if self.main.read_only is None:
            self.main.add_site(site.id, site.to_document(), file)

    def _file_of(self, site_id: str) -> str:
        """Where a site's data lives: a file relative to the main store's folder, or a PostgreSQL schema."""
        if self.settings.store.url is not None:
            from service.store.postgres import site_schema

            return site_schema(site_id)
        return f"{self.settings.store.path.stem}.sites/{site_id}.db"

    def _store(self, file: str) -> Store:
        """A store over ``file`` (``""``: the main store): a SQLite file, or a schema of the PostgreSQL database."""
        s = self.settings.store
        options: dict[str, Any] = {"synchronous": s.synchronous, "busy_timeout_ms": s.busy_timeout_ms}
        if s.url is not None:
            from service.store.postgres import MAIN_SCHEMA

            return Store.postgresql(s.url.get_secret_value(), schema=file or MAIN_SCHEMA, **options)
        return Store(s.path.parent / file if file else s.path, **options)

    def _remove_data(self, file: str | None) -> None:
        """Delete a site's data (``file`` as :meth:`_file_of` says, or the SQLite file's path): its SQLite file
        and the WAL and shared-memory files, or its PostgreSQL schema."""
        s = self.settings.store
        if not file:
            return
        if s.url is not None:
            from service.store.postgres import drop_schema

            drop_schema(s.url.get_secret_value(), file)
            return
        path = s.path.parent / file
        for suffix in ("", "-wal", "-shm"):
            Path(f"{path}{suffix}").unlink(missing_ok=True)

    def _open(self, site: Site, file: str, *, publish: bool = True) -> Engine:
        """The engine of ``site`` over its store (``""``: the main store); served at once when ``publish``."""
        store = self._store(file) if file else self.main
        engine = Engine(store, self.settings, self.telemetry, site=site)
        for fn in self._listeners:
            engine.add_listener(fn)
        if publish:
            self._publish(engine)
        return engine

    def _publish(self, engine: Engine) -> None:
        self._engines = {**self._engines, engine.site.id: engine}  # one reference swap: readers never lock
        self._documents = {**self._documents, engine.site.id: engine.site}

    def _drop(self, engine: Engine) -> None:
        self._engines = {k: e for k, e in self._engines.items() if e is not engine}
        engine.close()
        if engine.store is not self.main:
            engine.store.close()


def _configured(entry: str | dict[str, Any]) -> Site:
    """A ``sites`` setting entry: a site-document file or a document."""
    return load_site_file(entry) if isinstance(entry, str) else Site.from_document(entry)


def _check_same(registered: Site, site: Site) -> None:
    differs = registered.differences(site)
    if differs:
        raise SiteConflictError(
            f"site {site.id!r} is registered with another document: " + "; ".join(differs), field="id"
        )
