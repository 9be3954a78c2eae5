"""The durable store: SQLite (the default) or PostgreSQL holding observations, model versions and the active version.

SQLite is described here; PostgreSQL (``store.url``, :meth:`Store.postgresql`)
has the same behaviour, its own durability and failure notes in
:mod:`~service.store.postgres`.

Durability: the database runs in WAL journal mode and every write is one
explicit ``BEGIN IMMEDIATE .. COMMIT`` transaction (a whole batch of
observations is one transaction).  :meth:`Store.add_observations` returns only
after ``COMMIT``; the front doors acknowledge only after it returns.  With WAL,
a committed transaction is in the WAL file (at least in the OS page cache) when
``COMMIT`` returns, so killing the process (``kill -9``) cannot lose it, whatever
``synchronous`` is; ``synchronous=FULL`` (the default) also fsyncs the WAL at
each commit, so acknowledged data survives power loss and OS crashes as well.
``NORMAL`` is faster for heavy ingest and still safe against process kills.
:meth:`Store.pragmas` reports what the write connection really runs with.

Bearings are stored as little-endian float64 blobs in radians, NaN for an
unseen landmark; model versions as opaque npz bytes (written and read by
:mod:`service.snapshot`, never unpickled) plus JSON metadata.

Modules:

* :mod:`~service.store.repository`: :class:`Store`, the queries (the same for both databases).
* :mod:`~service.store.backend`: what the queries need of a database, and the few places the dialects differ.
* :mod:`~service.store.connections`: SQLite's writer, per-thread readers, read-only mode and its probe.
* :mod:`~service.store.postgres`, :mod:`~service.store.pg_schema`: PostgreSQL's connections and tables.
* :mod:`~service.store.access`: whether the file can be written now, and why not.
* :mod:`~service.store.errors`: the errors, members of the core's ``BearlocError`` family (503).
* :mod:`~service.store.records`: the records that go in and come out.
* :mod:`~service.store.schema`: the SQLite schema and the bearings blob format (the same in both).
"""

from __future__ import annotations

from service.store.access import unwritable_reason
from service.store.backend import WriterPragmas
from service.store.errors import StoreOpenError, StoreReadOnlyError, StoreUnavailableError
from service.store.records import (
    ModelRecord,
    NewObservation,
    ObservationArrays,
    RobotSummary,
    SiteRecord,
    StoredObservation,
)
from service.store.repository import Store
from service.store.schema import SCHEMA_VERSION

__all__ = [
    "SCHEMA_VERSION",
    "ModelRecord",
    "NewObservation",
    "ObservationArrays",
    "RobotSummary",
    "SiteRecord",
    "Store",
    "StoreOpenError",
    "StoreReadOnlyError",
    "StoreUnavailableError",
    "StoredObservation",
    "WriterPragmas",
    "unwritable_reason",
]
