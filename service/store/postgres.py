"""The PostgreSQL backend of the store (``store.url = "postgresql://..."``; driver psycopg 3).

Layout: one database holds every site; each store is one PostgreSQL schema of
it (the main store :data:`MAIN_SCHEMA`, every other site :func:`site_schema`),
with the same tables as the SQLite file (``observations``, ``models``,
``activations``, ``state``, ``sites``), created when missing.  Identity columns
stand for SQLite's AUTOINCREMENT (ids increase and are never reused; a batch
that was rolled back may leave a gap, since sequences are not transactional),
``bytea`` for blobs (the bearings in the same little-endian float64 format),
``double precision`` for SQLite's ``REAL``, and ``COLLATE "C"`` on the text
columns the queries order by (byte order, as SQLite).  The SQL function
``bearings_complete`` is defined in each schema.  The database is bearloc's
own: removing a site drops its schema.

Connections: one write connection behind a lock, and a small pool of read
connections (a reader is taken for one query and given back; at most
:data:`MAX_IDLE_READERS` wait idle), so the number of server connections follows
the number of concurrent reads, not of threads.  Every connection runs with
``search_path`` set to the store's schema, ``lock_timeout`` = ``busy_timeout_ms``
and ``synchronous_commit`` = ``on`` for ``synchronous = "FULL"`` (a commit returns
once its WAL is flushed to disk: acknowledged rows survive a server crash and
power loss) or ``off`` for ``"NORMAL"`` (faster; a crash of the *server* may lose
the last few hundred milliseconds of acknowledged commits, never consistency;
a killed bearloc process loses nothing either way).  :meth:`PgConnections.writer_pragmas`
reports ``journal_mode = "wal"`` (PostgreSQL always logs before it commits) and
``synchronous_commit`` as the server says it.  ``pragma(name)`` is ``SHOW name``.

Transactions: every write is one ``BEGIN .. COMMIT`` on the writer, which first
takes a transaction-level advisory lock of the schema (what SQLite's
``BEGIN IMMEDIATE`` is: one writer per store at a time, also across processes,
so ids commit in order and watermarks never skip a row); it waits at most
``lock_timeout``.  An observation batch is one transaction and returns only after
``COMMIT``.

Failures: every ``psycopg.Error`` leaves this module as
:class:`StoreUnavailableError` with the server's (or libpq's) message as the
reason: the server down or unreachable, a refused statement, a lock timeout.
A connection that died (the server restarted) is replaced on next use: a read
is retried once on a newly opened connection (never another idle one, which
died with it), a write only when it failed at its
``BEGIN`` (nothing was sent yet), and a writer a failed write left unusable (in a
transaction, or in pipeline mode: lost during an ``executemany``) is closed; so
writes resume by themselves once the server is back, without restarting the
service.  The store cannot be opened while the server is unreachable
(:class:`StoreOpenError`, the service does not start).

Read-only mode, the nearest thing to SQLite's unwritable file: a server that
refuses writes (a hot standby, ``default_transaction_read_only``; SQLSTATE
25006) puts the store in read-only mode: reads are served, writes refused with
:class:`StoreReadOnlyError`; at most every ``probe_every_s`` a write attempt or
readiness tries one tiny write and leaves read-only mode when it commits.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager, suppress
from typing import Any

import psycopg
from psycopg import sql
from psycopg.conninfo import conninfo_to_dict, make_conninfo

from service.store.backend import OBSERVATION_COLUMNS, Tx, WriterPragmas
from service.store.errors import StoreOpenError, StoreReadOnlyError, StoreUnavailableError
from service.store.pg_schema import DDL, MAIN_SCHEMA, site_schema
from service.store.read_only import ReadOnlyMode
from service.store.schema import SCHEMA_VERSION

__all__ = ["MAIN_SCHEMA", "PgConnections", "describe", "drop_schema", "site_schema"]

log = logging.getLogger("service.store")
_IDLE = psycopg.pq.TransactionStatus.IDLE

#: read connections kept open while idle, per store
MAX_IDLE_READERS = 8


def describe(url: str, schema: str) -> str:
    """Where a store is, for messages: server, database and schema (never the password)."""
    p = conninfo_to_dict(url)
    user = f"{p['user']}@" if p.get("user") else ""
    return f"postgresql://{user}{p.get('host', '')}:{p.get('port', 5432)}/{p.get('dbname', '')} schema {schema}"


def drop_schema(url: str, schema: str) -> None:
    """Delete a store's schema and everything in it (a removed site); nothing when there is none."""
    try:
        with psycopg.connect(_conninfo(url), autocommit=True) as conn:
            conn.execute(sql.SQL("DROP SCHEMA IF EXISTS {} CASCADE").format(sql.Identifier(schema)))
    except psycopg.Error as exc:
        raise StoreUnavailableError(_reason(exc)) from exc


class PgConnections:
    """The connections of one store (one schema) and its read-only state; safe to share between threads.

    Args:
        url: the database, a libpq URL (``postgresql://user:password@host:port/dbname?...``).
        schema: the store's schema (created with its tables when missing).
        synchronous: ``"FULL"`` (``synchronous_commit = on``) or ``"NORMAL"`` (``off``).
        busy_timeout_ms: ``lock_timeout``: how long a write waits for another writer of the schema.
        probe_every_s: at most how often read-only mode looks again whether the server takes writes.

    Raises:
        StoreOpenError: the server cannot be reached, or refuses the schema (its reason).
    """

    def __init__(self, url: str, *, schema: str, synchronous: str, busy_timeout_ms: int, probe_every_s: float) -> None:
        self._conninfo = _conninfo(url)
        self.schema = schema
        self.location = describe(url, schema)
        self._settings = (
            ("synchronous_commit", "on" if synchronous == "FULL" else "off"),
            ("lock_timeout", f"{int(busy_timeout_ms)}ms"),
        )
        self._lock_key = int.from_bytes(hashlib.sha256(f"bearloc:{schema}".encode()).digest()[:8], "big", signed=True)
        self._write_lock = threading.Lock()
        self._idle_lock = threading.Lock()
        self._idle: list[psycopg.Connection[Any]] = []  # read connections waiting for a query
        self._closed = False
        self._write_failure: str | None = None  # the last write's error until a write succeeds (readiness)
        self._mode = ReadOnlyMode(self.location, probe_every_s)  # why the server refuses writes now, if it does
        try:
            self._writer = self._connect(create=True)
        except psycopg.Error as exc:
            raise StoreOpenError(self.location, _reason(exc)) from exc

    @property
    def read_only(self) -> str | None:
        """Why the store refuses writes now (the server takes none), or ``None`` while it is writable."""
        return self._mode.reason

    def _connect(self, *, create: bool = False) -> psycopg.Connection[Any]:
        """A new connection with the store's session settings; with ``create``, the schema and tables made first."""
        conn = psycopg.connect(self._conninfo, autocommit=True)
        try:
            ident = sql.Identifier(self.schema)
            if create:
                self._require_utf8(conn)  # before the schema is made in a database the store would refuse
                with conn.transaction():
                    conn.execute("SELECT pg_advisory_xact_lock(%s)", (self._lock_key,))
                    conn.execute(sql.SQL("CREATE SCHEMA IF NOT EXISTS {}").format(ident))
                    conn.execute(sql.SQL("SET LOCAL search_path TO {}").format(ident))
                    for statement in DDL:
                        conn.execute(statement)
                    conn.execute(
                        "INSERT INTO state (key, value) VALUES ('schema_version', %s)"
                        " ON CONFLICT (key) DO UPDATE SET value = excluded.value",
                        (str(SCHEMA_VERSION),),
                    )
            conn.execute(sql.SQL("SET search_path TO {}").format(ident))
            for name, value in self._settings:
                conn.execute(sql.SQL("SET {} TO {}").format(sql.Identifier(name), sql.Literal(value)))
        except BaseException:
            conn.close()
            raise
        return conn

    def _require_utf8(self, conn: psycopg.Connection[Any]) -> None:
        """Refuse (:class:`StoreOpenError`) a database that is not UTF8: in ``SQL_ASCII`` (what initdb makes without
        a locale) psycopg reads text as bytes, and no site id or lease owner would compare equal to its str."""
        row = conn.execute("SHOW server_encoding").fetchone()
        name = row[0] if row else "unknown"
        name = name.decode() if isinstance(name, bytes) else str(name)
        if name.upper() != "UTF8":
            raise StoreOpenError(
                self.location,
                f"the database's encoding is {name}; bearloc needs a UTF8 database "
                "(CREATE DATABASE ... ENCODING 'UTF8' TEMPLATE template0, or initdb -E UTF8)",
            )

    # -- reading ----------------------------------------------------------------------

    def _take(self) -> psycopg.Connection[Any]:
        if self._closed:
            raise RuntimeError("store is closed")
        with self._idle_lock:
            while self._idle:
                conn = self._idle.pop()
                if not conn.closed:
                    return conn
        return self._connect()

    def _give(self, conn: psycopg.Connection[Any]) -> None:
        with self._idle_lock:
            if not (self._closed or conn.closed or len(self._idle) >= MAX_IDLE_READERS):
                self._idle.append(conn)
                return
        conn.close()

    def _read(self, query: str, params: Sequence[Any], one: bool) -> Any:
        for attempt in (1, 2):
            conn = None
            try:
                conn = self._take() if attempt == 1 else self._connect()  # not another idle one: dead as well
                cur = conn.execute(_pg(query), params)
                return cur.fetchone() if one else cur.fetchall()
            except psycopg.OperationalError as exc:
                if attempt == 1 and conn is not None and conn.closed:
                    continue  # a connection that died meanwhile (the server restarted): once more on a new one
                raise StoreUnavailableError(_reason(exc)) from exc
            except psycopg.Error as exc:
                raise StoreUnavailableError(_reason(exc)) from exc
            finally:
                if conn is not None:
                    self._give(conn)
        raise AssertionError("unreachable")

    def fetchall(self, sql: str, params: Sequence[Any] = ()) -> list[Any]:
        """Every row of one read query; :class:`StoreUnavailableError` on failure."""
        rows: list[Any] = self._read(sql, params, one=False)
        return rows

    def fetchone(self, sql: str, params: Sequence[Any] = ()) -> Any:
        """The first row of one read query (``None`` when there is none); :class:`StoreUnavailableError` on failure."""
        return self._read(sql, params, one=True)

    # -- writing ----------------------------------------------------------------------

    def _begin(self) -> psycopg.Connection[Any]:
        """``BEGIN`` and the schema's write lock on the writer, in one round trip (reconnected when it died; write
        lock held)."""
        conn = self._writer
        if conn.closed:
            conn = self._writer = self._connect()
        begin = f"BEGIN; SELECT pg_advisory_xact_lock({self._lock_key:d})"  # an int: no parameter, one round trip
        try:
            conn.execute(begin)
        except psycopg.OperationalError:
            if not conn.closed:
                _rollback(conn)  # a lock timeout: the transaction must not stay open, aborted
                raise
            conn = self._writer = self._connect()  # it died since the last write; nothing was sent: once more
            try:
                conn.execute(begin)
            except BaseException:
                _rollback(conn)
                raise
        except BaseException:
            _rollback(conn)
            raise
        return conn

    @contextmanager
    def transaction(self) -> Iterator[Tx]:
        """One ``BEGIN .. COMMIT`` on the write connection; rolled back on error (see the module doc).

        Errors of the caller's own (``NotFoundError``) pass through after the rollback.
        """
        with self._write_lock:
            if self._closed:
                raise RuntimeError("store is closed")
            self._mode.require(self._leave_probe)
            try:
                conn = self._begin()
                try:
                    yield _PgTx(conn)
                    conn.execute("COMMIT")
                except BaseException:
                    _rollback(conn)
                    raise
            except psycopg.errors.ReadOnlySqlTransaction as exc:
                self._mode.enter(_reason(exc))
                raise StoreReadOnlyError(self.location, _reason(exc)) from exc
            except psycopg.Error as exc:
                self._write_failure = f"{type(exc).__name__}: {_reason(exc)}"
                w = self._writer  # lost mid-pipeline (executemany), it stays in pipeline mode, refusing all: a new one
                if not w.closed and (w.pgconn.pipeline_status or w.info.transaction_status != _IDLE):
                    w.close()
                raise StoreUnavailableError(_reason(exc)) from exc
            self._write_failure = None

    def require_writable(self) -> None:
        """Raise :class:`StoreReadOnlyError` when the store is read-only (looking again when a probe is due)."""
        if self._mode.reason is None:
            return
        with self._write_lock:
            self._mode.require(self._leave_probe)

    def check_writable(self) -> None:
        """Raise unless the store can take writes now (readiness): read-only mode until a probe write commits;
        after a failed write (the server was down), one tiny write, so readiness comes back by itself."""
        self.require_writable()
        if self._write_failure is None:
            return
        with self.transaction() as tx:
            _probe_write(tx)

    def _leave_probe(self) -> str | None:
        """Read-only mode's probe (:meth:`ReadOnlyMode.try_leave`; write lock held): one tiny write; ``None`` once
        it committed, else why not (a server still refusing writes names the new reason)."""
        try:
            conn = self._begin()
            try:
                _probe_write(_PgTx(conn))
                conn.execute("COMMIT")
            except BaseException:
                _rollback(conn)
                raise
        except psycopg.Error as exc:
            if isinstance(exc, psycopg.errors.ReadOnlySqlTransaction):
                self._mode.reason = _reason(exc)
            return _reason(exc)
        self._write_failure = None
        return None

    # -- the PostgreSQL dialect of the queries (service.store.backend.Backend) ---------

    def frames(self) -> str:
        """Always the columns: every schema this code makes has them."""
        return "frame, heading"

    def insert_observations(self, tx: Tx, rows: Sequence[tuple[Any, ...]]) -> list[int]:
        """One pipelined ``executemany .. RETURNING id``: the new ids, in the order of ``rows``."""
        assert isinstance(tx, _PgTx)
        return tx.returning_ids(
            f"INSERT INTO observations ({OBSERVATION_COLUMNS}) VALUES ({', '.join('?' * 11)}) RETURNING id", rows
        )

    def insert_model(self, tx: Tx, created: float, blob: bytes, meta: str) -> int:
        """``INSERT .. RETURNING version``."""
        cur = tx.execute(
            "INSERT INTO models (created, blob, meta) VALUES (?, ?, ?) RETURNING version", (created, blob, meta)
        )
        return int(cur.fetchone()[0])

    # -- diagnostics and closing ------------------------------------------------------

    def reader_pragma(self, name: str) -> Any:
        """``SHOW name`` (a server setting) on a read connection; ``None`` for a setting the server does not know."""
        if not name.isidentifier():
            raise ValueError(f"bad pragma name {name!r}")
        try:
            row = self.fetchone(f"SHOW {name}")
        except StoreUnavailableError as exc:
            if isinstance(exc.__cause__, psycopg.errors.UndefinedObject):
                return None
            raise
        return None if row is None else row[0]

    def writer_pragmas(self) -> WriterPragmas:
        """``journal_mode = "wal"`` and the write connection's ``synchronous_commit`` (module doc)."""
        with self._write_lock:
            if self._closed:
                raise RuntimeError("store is closed")
            try:
                if self._writer.closed:
                    self._writer = self._connect()
                row = self._writer.execute("SHOW synchronous_commit").fetchone()
            except psycopg.Error as exc:
                raise StoreUnavailableError(_reason(exc)) from exc
        return WriterPragmas(journal_mode="wal", synchronous=str(row[0]) if row else "")

    def close(self) -> None:
        """Close every connection (safe to call twice)."""
        with self._write_lock:
            if self._closed:
                return
            self._closed = True
            with self._idle_lock:
                idle, self._idle = self._idle, []
            for conn in idle:
                conn.close()
            self._writer.close()


class _PgTx:
    """A write transaction's connection as the queries see it (:class:`~service.store.backend.Tx`)."""

    def __init__(self, conn: psycopg.Connection[Any]) -> None:
        self._conn = conn

    def execute(self, query: str, parameters: Sequence[Any] = (), /) -> psycopg.Cursor[Any]:
        return self._conn.execute(_pg(query), parameters)

    def executemany(self, query: str, parameters: Iterable[Sequence[Any]], /) -> psycopg.Cursor[Any]:
        cur = self._conn.cursor()
        cur.executemany(_pg(query), parameters)
        return cur

    def returning_ids(self, query: str, rows: Sequence[Sequence[Any]]) -> list[int]:
        """``executemany`` of an ``INSERT .. RETURNING id``: one id per row, in order."""
        cur = self._conn.cursor()
        cur.executemany(_pg(query), rows, returning=True)
        ids: list[int] = []
        while True:
            row = cur.fetchone()
            if row is not None:
                ids.append(int(row[0]))
            if not cur.nextset():
                return ids


def _pg(query: str) -> str:
    """The shared queries' ``?`` placeholders as psycopg's ``%s`` (the queries hold no ``?`` or ``%`` otherwise)."""
    if "%" in query:
        raise ValueError(f"a store query may not contain '%': {query!r}")
    return query.replace("?", "%s")


def _rollback(conn: psycopg.Connection[Any]) -> None:
    """Roll back an open transaction; never masks the real error (the connection may be gone)."""
    if not conn.closed and conn.info.transaction_status != _IDLE:
        with suppress(psycopg.Error):
            conn.execute("ROLLBACK")


def _probe_write(tx: Tx) -> None:
    """The tiny write that proves the server takes writes (one row of ``state``; inside the caller's transaction)."""
    tx.execute(
        "INSERT INTO state (key, value) VALUES ('write_probe', ?)"
        " ON CONFLICT (key) DO UPDATE SET value = excluded.value",
        (str(time.time()),),
    )


def _conninfo(url: str) -> str:
    """``url`` with bearloc's defaults where it sets none: a 10 s connect timeout and the application name."""
    params = conninfo_to_dict(url)
    params.setdefault("connect_timeout", 10)
    params.setdefault("application_name", "bearloc")
    return make_conninfo("", **params)


def _reason(exc: psycopg.Error) -> str:
    """The server's message for a failed statement; libpq's (on one line) for a connection that failed."""
    primary = exc.diag.message_primary if exc.diag is not None else None
    text = primary or " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return text or type(exc).__name__
