"""The SQLite connections of one store file: the writer, one reader per thread, and read-only mode.

Threads: one write connection behind a lock (SQLite has a single writer
anyway) and one read connection per reading thread, so reads never wait for a
commit's fsync.  Every write is one ``BEGIN IMMEDIATE .. COMMIT`` on the
writer (:meth:`Connections.transaction`).

Read-only mode, the state :attr:`Connections.read_only` (``None`` = writable)::

    writable  --- a write fails and os.access says the file is unwritable,
                  or check_writable() finds it unwritable (at most every probe_every_s) --->  read-only
    read-only --- a probe (at most every probe_every_s, on a write attempt or
                  check_writable()): os.access says writable AND a tiny probe
                  write commits --->  writable

While read-only, reads are served and every write is refused with
:class:`StoreReadOnlyError` before SQLite is asked to write, so the file stays
byte-identical.

Opened read-only (the file was not writable at start): read connections use
the URI ``file:...?mode=ro``, which reads a WAL database when its ``-wal`` and
``-shm`` files exist (or can be created, e.g. an immutable file in a writable
folder).  A cleanly closed WAL database on a read-only folder has neither, and
``mode=ro`` cannot open it (``SQLITE_CANTOPEN``: the ``-shm`` cannot be
created); then, and only when no ``-wal`` file with content exists (every
committed row is in the main file), they use ``immutable=1``, which skips
locking and the WAL.  ``immutable=1`` with a non-empty ``-wal`` would silently
miss committed rows, so that case is an open error instead.  An immutable
connection trusts that nobody changes the file while it is open: true while
the file cannot be written here; when it becomes writable every thread swaps
its connection for a normal one on its next read (a connection generation),
before this process's first write reaches a checkpoint (tiny probe writes
stay in the WAL).

Errors: no ``sqlite3.Error`` leaves this module; each is raised again as
:class:`StoreUnavailableError` (or :class:`StoreReadOnlyError` when the file
turned out unwritable) with SQLite's message as the reason.
"""

from __future__ import annotations

import logging
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

from service.store.access import unwritable_reason
from service.store.backend import OBSERVATION_COLUMNS, Tx, WriterPragmas
from service.store.errors import StoreOpenError, StoreReadOnlyError, StoreUnavailableError
from service.store.read_only import ReadOnlyMode
from service.store.schema import ADDED_COLUMNS, SCHEMA, SCHEMA_VERSION, bearings_complete, migrate

log = logging.getLogger("service.store")

#: ``PRAGMA synchronous`` values by the number SQLite reports
_SYNCHRONOUS_NAMES = {0: "OFF", 1: "NORMAL", 2: "FULL", 3: "EXTRA"}


class Connections:
    """The connections to one SQLite file and its read-only state; safe to share between threads.

    Args:
        path: the database file (its folder exists).
        synchronous: ``"FULL"`` or ``"NORMAL"``, for every connection that may write.
        busy_timeout_ms: how long a connection waits for a lock held elsewhere.
        probe_every_s: at most how often read-only mode looks again whether the file is writable.

    Raises:
        StoreOpenError: the file can be neither opened for writing nor read.
    """

    def __init__(self, path: Path, *, synchronous: str, busy_timeout_ms: int, probe_every_s: float) -> None:
        self.path = path
        self._synchronous = synchronous
        self._busy_timeout_ms = busy_timeout_ms
        self._probe_every_s = probe_every_s
        self._write_lock = threading.Lock()
        self._readers_lock = threading.Lock()
        # one read connection per thread that reads, with the thread it belongs to (see _reader)
        self._readers: list[tuple[threading.Thread, sqlite3.Connection]] = []
        self._local = threading.local()
        self._closed = False
        self._write_failure: str | None = None  # the last write's SQLite error until a write succeeds (readiness)
        self._mode = ReadOnlyMode(path, probe_every_s)  # why the store cannot be written now, if it cannot
        self._read_uri: str | None = None  # URI of read connections while opened read-only; None = normal
        self._generation = 0  # bumped when read connections must be reopened (read-only <-> writable)
        self._writer: sqlite3.Connection | None = None
        self._has_frames = False  # whether the file has the frame and heading columns (see frames)
        reason = unwritable_reason(self.path)
        if reason is None:
            try:
                self._writer = self._open_writer()
                return
            except sqlite3.Error as exc:
                reason = unwritable_reason(self.path)
                if reason is None:  # not a read-only condition (corrupt file, locked...): refuse to start
                    raise StoreOpenError(self.path, exc) from exc
        if not self.path.exists():
            raise StoreOpenError(self.path, f"no such file, and it cannot be created: {reason}")
        self._open_read_only(reason)

    @property
    def read_only(self) -> str | None:
        """Why the store refuses writes now, or ``None`` while it is writable."""
        return self._mode.reason

    # -- opening ----------------------------------------------------------------------

    def _finish(self, conn: sqlite3.Connection) -> None:
        """What every connection gets: the busy timeout and the ``bearings_complete`` SQL function."""
        conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout_ms)}")
        conn.create_function("bearings_complete", 1, bearings_complete, deterministic=True)

    def _connect_writable(self) -> sqlite3.Connection:
        """A normal connection: WAL journal and the configured ``synchronous`` (the writer's durability)."""
        conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        try:
            conn.execute("PRAGMA journal_mode = WAL")
            conn.execute(f"PRAGMA synchronous = {self._synchronous}")
            self._finish(conn)
        except BaseException:
            conn.close()
            raise
        return conn

    def _connect_reader(self) -> sqlite3.Connection:
        """A read connection: normal, or through the read-only URI (``query_only``) while opened read-only."""
        if self._read_uri is None:
            return self._connect_writable()
        conn = sqlite3.connect(self._read_uri, uri=True, isolation_level=None, check_same_thread=False)
        try:
            conn.execute("PRAGMA query_only = 1")
            self._finish(conn)
        except BaseException:
            conn.close()
            raise
        return conn

    def _open_writer(self) -> sqlite3.Connection:
        """The write connection, with the schema in place."""
        conn = self._connect_writable()
        try:
            conn.executescript(SCHEMA)
            migrate(conn)  # a file of an older schema: its missing columns added, its rows kept
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except BaseException:
            conn.close()
            raise
        return conn

    def _open_read_only(self, reason: str) -> None:
        """Start in read-only mode: ``mode=ro``, or ``immutable=1`` when that is the only way and safe (module doc)."""
        base = self.path.absolute().as_uri()
        wal = self.path.with_name(self.path.name + "-wal")
        tried: list[str] = []
        for query in ("mode=ro", "immutable=1"):
            if query == "immutable=1" and wal.exists() and wal.stat().st_size > 0:
                tried.append("immutable=1: not used, the -wal file holds committed rows the main file lacks")
                break
            self._read_uri = f"{base}?{query}"
            try:
                probe = self._connect_reader()
                try:
                    probe.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
                    probe.execute("SELECT 1 FROM state LIMIT 1").fetchall()  # a bearloc store, schema in place
                finally:
                    probe.close()
            except sqlite3.Error as exc:
                tried.append(f"{query}: {exc}")
                continue
            self._mode.reason = reason
            log.warning(
                "store %s is read-only (%s): opened with %s; serving reads, refusing writes, "
                "looking again every %.3g s",
                self.path,
                reason,
                query,
                self._probe_every_s,
            )
            return
        self._read_uri = None
        raise StoreOpenError(self.path, f"read-only ({reason}) and cannot be read either: {'; '.join(tried)}")

    # -- reading ----------------------------------------------------------------------

    def _reader(self) -> sqlite3.Connection:
        """This thread's read connection (opened on first use, reopened after a read-only <-> writable switch)."""
        if self._closed:
            raise RuntimeError("store is closed")
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is not None and getattr(self._local, "generation", 0) != self._generation:
            # the store changed between read-only and writable: this thread's connection is of the old kind
            with self._readers_lock:
                self._readers = [(t, c) for t, c in self._readers if c is not conn]
            conn.close()
            conn = None
        if conn is None:
            conn = self._connect_reader()
            self._local.conn = conn
            self._local.generation = self._generation
            with self._readers_lock:
                # connections of threads that have ended are closed here: short-lived threads (a
                # background retrain each time) must not pile up connections, page caches and fds
                alive = []
                for thread, old in self._readers:
                    if thread.is_alive():
                        alive.append((thread, old))
                    else:
                        old.close()
                alive.append((threading.current_thread(), conn))
                self._readers = alive
        return conn

    def fetchall(self, sql: str, params: Sequence[Any] = ()) -> list[Any]:
        """Every row of one read query on this thread's read connection; :class:`StoreUnavailableError` on failure."""
        try:
            return self._reader().execute(sql, params).fetchall()
        except sqlite3.Error as exc:
            raise StoreUnavailableError.from_sqlite(exc) from exc

    def fetchone(self, sql: str, params: Sequence[Any] = ()) -> Any:
        """The first row of one read query (``None`` when there is none); :class:`StoreUnavailableError` on failure."""
        try:
            return self._reader().execute(sql, params).fetchone()
        except sqlite3.Error as exc:
            raise StoreUnavailableError.from_sqlite(exc) from exc

    # -- writing ----------------------------------------------------------------------

    @contextmanager
    def transaction(self) -> Iterator[sqlite3.Connection]:
        """One ``BEGIN IMMEDIATE .. COMMIT`` on the write connection; rolled back on error.

        In read-only mode it raises :class:`StoreReadOnlyError` without touching
        SQLite; a write that fails because the file just became unwritable
        switches to read-only mode and raises the same; any other SQLite failure
        (disk full, I/O error, a constraint) raises :class:`StoreUnavailableError`.
        Errors of the caller's own (``NotFoundError``) pass through after the rollback.
        """
        with self._write_lock:
            if self._closed:
                raise RuntimeError("store is closed")
            self._mode.try_leave(self._leave_probe)
            conn = self._writer
            if self._mode.reason is not None or conn is None:
                raise StoreReadOnlyError(self.path, self._mode.reason or "no write connection")
            try:
                conn.execute("BEGIN IMMEDIATE")
                try:
                    yield conn
                    conn.execute("COMMIT")
                except BaseException:
                    # SQLite may already have rolled back (disk full, I/O error): never mask the real error
                    if conn.in_transaction:
                        with suppress(sqlite3.Error):
                            conn.execute("ROLLBACK")
                    raise
            except sqlite3.Error as exc:
                reason = unwritable_reason(self.path)
                if reason is not None:  # EROFS / EPERM come back as "disk I/O error": os.access says which
                    self._mode.enter(reason)
                    raise StoreReadOnlyError(self.path, reason) from exc
                self._write_failure = f"{type(exc).__name__}: {exc}"
                raise StoreUnavailableError.from_sqlite(exc) from exc
            self._write_failure = None

    def require_writable(self) -> None:
        """Raise :class:`StoreReadOnlyError` when the store is read-only (looking again when a probe is due)."""
        if self._mode.reason is None:
            return
        with self._write_lock:
            self._mode.require(self._leave_probe)

    def check_writable(self) -> None:
        """Raise unless the store can take writes now (for readiness).

        Read-only mode: :class:`StoreReadOnlyError` until a probe (at most every
        ``probe_every_s``) finds the file writable again.  Otherwise it looks with
        ``os.access`` at most every ``probe_every_s`` (so readiness turns false
        when the file becomes unwritable even while nothing is written), and after
        a failed write (disk full) it retries one tiny write, so readiness comes
        back by itself once the cause is gone (:class:`StoreUnavailableError` until then).
        """
        if self._mode.reason is None and self._mode.probe_due():
            reason = unwritable_reason(self.path)
            if reason is not None:
                with self._write_lock:
                    self._mode.enter(reason)
        self.require_writable()
        if self._write_failure is None:
            return
        with self.transaction() as conn:
            _probe_write(conn)

    # -- read-only mode ---------------------------------------------------------------

    def _leave_probe(self) -> str | None:
        """Read-only mode's probe (:meth:`ReadOnlyMode.try_leave`; write lock held): when the file looks writable,
        open a writer and commit a tiny write, then swap the connections back to normal; ``None`` once it did,
        else why not."""
        reason = unwritable_reason(self.path)
        if reason is not None:
            self._mode.reason = reason
            return reason
        try:
            writer = self._writer or self._open_writer()
        except sqlite3.Error as exc:
            return str(exc)
        try:
            writer.execute("BEGIN IMMEDIATE")
            _probe_write(writer)
            writer.execute("COMMIT")
        except sqlite3.Error as exc:
            if writer.in_transaction:
                with suppress(sqlite3.Error):
                    writer.execute("ROLLBACK")
            if writer is not self._writer:
                writer.close()
            return str(exc)
        self._writer = writer
        if self._read_uri is not None:  # opened read-only: every thread reopens a normal read connection
            self._read_uri = None
            self._generation += 1
        self._write_failure = None
        return None

    # -- the SQLite dialect of the queries (service.store.backend.Backend) -------------

    def frames(self) -> str:
        """``frame, heading``, or ``'world', NULL`` for a file of the first schema opened read-only (a writable one
        is migrated when it opens)."""
        if not self._has_frames:
            names = {r[1] for r in self.fetchall("PRAGMA table_info(observations)")}
            self._has_frames = all(name in names for name, _ in ADDED_COLUMNS)
            if not self._has_frames:
                return "'world', NULL"
        return "frame, heading"

    def insert_observations(self, tx: Tx, rows: Sequence[tuple[Any, ...]]) -> list[int]:
        """One ``executemany``; AUTOINCREMENT hands out seq+1, seq+2, ... inside this (write-locked) transaction."""
        seq = tx.execute("SELECT seq FROM sqlite_sequence WHERE name = 'observations'").fetchone()
        first = (0 if seq is None else int(seq[0])) + 1
        tx.executemany(f"INSERT INTO observations ({OBSERVATION_COLUMNS}) VALUES ({', '.join('?' * 11)})", rows)
        return list(range(first, first + len(rows)))

    def insert_model(self, tx: Tx, created: float, blob: bytes, meta: str) -> int:
        """The new row's id (the AUTOINCREMENT version)."""
        tx.execute("INSERT INTO models (created, blob, meta) VALUES (?, ?, ?)", (created, blob, meta))
        return int(tx.execute("SELECT last_insert_rowid()").fetchone()[0])

    # -- diagnostics and closing ------------------------------------------------------

    def reader_pragma(self, name: str) -> Any:
        """The value of ``PRAGMA name`` on this thread's read connection."""
        if not name.isidentifier():
            raise ValueError(f"bad pragma name {name!r}")
        row = self.fetchone(f"PRAGMA {name}")
        return None if row is None else row[0]

    def writer_pragmas(self) -> WriterPragmas:
        """The write connection's journal mode and ``synchronous``; :class:`StoreReadOnlyError` when there is none."""
        with self._write_lock:
            if self._closed:
                raise RuntimeError("store is closed")
            conn = self._writer
            if conn is None:
                raise StoreReadOnlyError(self.path, self._mode.reason or "no write connection")
            try:
                journal_mode = str(conn.execute("PRAGMA journal_mode").fetchone()[0])
                level = int(conn.execute("PRAGMA synchronous").fetchone()[0])
            except sqlite3.Error as exc:
                raise StoreUnavailableError.from_sqlite(exc) from exc
        return WriterPragmas(journal_mode=journal_mode, synchronous=_SYNCHRONOUS_NAMES.get(level, str(level)))

    def close(self) -> None:
        """Close every connection (the WAL is checkpointed by SQLite on the last close, when it can write)."""
        with self._write_lock:
            if self._closed:
                return
            self._closed = True
            with self._readers_lock:
                for _, conn in self._readers:
                    conn.close()
                self._readers.clear()
            if self._writer is not None:
                self._writer.close()


def _probe_write(conn: sqlite3.Connection) -> None:
    """The tiny write that proves the file takes writes (one row of ``state``; inside the caller's transaction)."""
    conn.execute(
        "INSERT INTO state (key, value) VALUES ('write_probe', ?)"
        " ON CONFLICT(key) DO UPDATE SET value = excluded.value",
        (str(time.time()),),
    )
