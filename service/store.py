"""The durable store: SQLite holding observations, model versions and the active version.

Durability: the database runs in WAL journal mode and every write is one
explicit ``BEGIN IMMEDIATE .. COMMIT`` transaction (a whole batch of
observations is one transaction).  :meth:`Store.add_observations` returns only
after ``COMMIT``; the front doors acknowledge only after it returns.  With WAL,
a committed transaction is in the WAL file (at least in the OS page cache) when
``COMMIT`` returns, so killing the process (``kill -9``) cannot lose it, whatever
``synchronous`` is; ``synchronous=FULL`` (the default) also fsyncs the WAL at
each commit, so acknowledged data survives power loss and OS crashes as well.
``NORMAL`` is faster for heavy ingest and still safe against process kills.

Bearings are stored as little-endian float64 blobs in radians, NaN for an
unseen landmark; model versions as opaque npz bytes (written and read by
:mod:`service.snapshot`, never unpickled) plus JSON metadata.

Threads: one write connection behind a lock (SQLite has a single writer
anyway) and one read connection per reading thread, so reads never wait for a
commit's fsync.
"""

from __future__ import annotations

import json
import logging
import math
import os
import sqlite3
import struct
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.core.errors import NotFoundError

log = logging.getLogger(__name__)

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS observations (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    robot_id    TEXT    NOT NULL,
    t           REAL,
    received    REAL    NOT NULL,
    n_landmarks INTEGER NOT NULL,
    bearings    BLOB    NOT NULL,
    x           REAL,
    y           REAL,
    cell        INTEGER,
    source      TEXT    NOT NULL
);
CREATE INDEX IF NOT EXISTS observations_robot ON observations (robot_id, id);
CREATE INDEX IF NOT EXISTS observations_labelled ON observations (id) WHERE cell IS NOT NULL;
CREATE TABLE IF NOT EXISTS models (
    version  INTEGER PRIMARY KEY AUTOINCREMENT,
    created  REAL    NOT NULL,
    blob     BLOB    NOT NULL,
    meta     TEXT    NOT NULL
);
CREATE TABLE IF NOT EXISTS activations (
    id       INTEGER PRIMARY KEY AUTOINCREMENT,
    version  INTEGER NOT NULL,
    at       REAL    NOT NULL
);
CREATE TABLE IF NOT EXISTS state (
    key      TEXT PRIMARY KEY,
    value    TEXT NOT NULL
);
"""


@dataclass(frozen=True)
class NewObservation:
    """An observation about to be stored: bearings in radians (NaN = unseen), label already resolved.

    Attributes:
        robot_id: who saw it.
        t: the robot's own time stamp, seconds, or ``None``.
        bearings: ``(n_landmarks,)`` radians, wrapped, NaN where unseen.
        position: true ``(x, y)`` metres, or ``None``.
        cell: 1-based true cell (given, or derived from ``position``), or ``None`` (unlabelled).
        source: the front door it came through ("rest" | "zenoh" | ...).
    """

    robot_id: str
    t: float | None
    bearings: NDArray[np.float64]
    position: tuple[float, float] | None
    cell: int | None
    source: str


@dataclass(frozen=True)
class StoredObservation:
    """One stored observation as read back; ``bearings`` radians with ``None`` for unseen."""

    id: int
    robot_id: str
    t: float | None
    received: float
    bearings: list[float | None]
    position: tuple[float, float] | None
    cell: int | None
    source: str


@dataclass(frozen=True)
class ObservationArrays:
    """Observations as arrays for training or replay.

    Attributes:
        ids: ``(m,)`` row ids, increasing.
        X: ``(m, n_landmarks)`` radians, NaN where unseen.
        cells: ``(m,)`` 1-based labels, 0 where unlabelled.
        positions: ``(m, 2)`` metres, NaN where unknown.
        robot_ids: ``m`` robot names, one per row.
        t: ``(m,)`` robot time, seconds, NaN where the observation carried none.
    """

    ids: NDArray[np.int64]
    X: NDArray[np.float64]
    cells: NDArray[np.int64]
    positions: NDArray[np.float64]
    robot_ids: list[str]
    t: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass(frozen=True)
class ModelRecord:
    """One stored model version's header (the blob is read separately)."""

    version: int
    created: float
    meta: dict[str, Any]


@dataclass(frozen=True)
class RobotSummary:
    """What the store knows about one robot."""

    robot_id: str
    last_seen: float
    n_observations: int


def _encode_bearings(b: NDArray[np.float64]) -> bytes:
    return np.ascontiguousarray(b, dtype="<f8").tobytes()


def _decode_bearings(blob: bytes) -> NDArray[np.float64]:
    return np.frombuffer(blob, dtype="<f8").astype(np.float64)


def _bearings_complete(blob: bytes | None) -> int:
    """SQL function ``bearings_complete(bearings)``: 1 when every bearing of the blob is a number (no NaN = unseen).

    Registered on every connection so "the newest complete observations" is one
    ``WHERE .. ORDER BY id DESC LIMIT n`` query that stops after ``n`` matches.
    """
    if not isinstance(blob, bytes) or len(blob) % 8:
        return 0
    return int(not any(math.isnan(v) for (v,) in struct.iter_unpack("<d", blob)))


class StoreOpenError(RuntimeError):
    """The store file cannot be opened at all (not for writing, nor read-only); the message says which file and why."""

    def __init__(self, path: Path, cause: sqlite3.Error | str) -> None:
        where = path if path.exists() else path.parent
        hint = "" if os.access(where, os.W_OK) else f" ({where} is not writable: read-only file or file system?)"
        super().__init__(f"cannot open the store {path}: {cause}{hint}")
        self.path = path


class StoreReadOnlyError(RuntimeError):
    """A write was refused because the store is in read-only mode (its file or folder cannot be written).

    Raised before SQLite is asked to write, so nothing in the file changes; REST
    answers it 503 ``store_read_only``, the zenoh node drops the sample (counted).
    """

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"store {path} is read-only ({reason}): reads are served, writes are refused")
        self.path = path
        self.reason = reason


def _describe_unwritable(target: Path) -> str:
    """Why ``target`` cannot be written: a read-only file system, or the file itself (immutable / permissions)."""
    folder = target if target.is_dir() else target.parent
    with suppress(OSError):
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return f"{folder} is on a read-only file system"
    return f"{target} is not writable (immutable file or no write permission)"


def unwritable_reason(path: Path) -> str | None:
    """Why the SQLite file ``path`` cannot take writes now, or ``None`` when it can.

    ``os.access(W_OK)`` is a real check even for root: it fails on a read-only
    mount (EROFS) and on an immutable file (``chattr +i``, EPERM); root only
    skips the permission bits.  The ``-wal`` / ``-shm`` files must be writable
    when they exist; the folder must be writable when one of them is missing
    (SQLite creates them on open).  A missing database file counts as writable
    when its folder is.
    """
    if not path.exists():
        return None if os.access(path.parent, os.W_OK) else _describe_unwritable(path.parent)
    if not os.access(path, os.W_OK):
        return _describe_unwritable(path)
    missing = False
    for suffix in ("-wal", "-shm"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            if not os.access(side, os.W_OK):
                return _describe_unwritable(side)
        else:
            missing = True
    if missing and not os.access(path.parent, os.W_OK):
        return _describe_unwritable(path.parent)
    return None


class Store:
    """SQLite store; safe to share between threads; :meth:`close` when done.

    Read-only mode: when the file (or its folder) cannot be written, at open
    time or later, the store keeps answering reads and refuses every write with
    :class:`StoreReadOnlyError` before SQLite is asked to write, so the file
    stays byte-identical.  At most every ``probe_every_s`` a write attempt or
    :meth:`check_writable` (readiness) looks again (``os.access``, then one tiny
    probe write) and leaves read-only mode once the file can be written.

    Opened read-only (the file was not writable at start): connections use the
    URI ``file:...?mode=ro``, which reads a WAL database when its ``-wal`` and
    ``-shm`` files exist (or can be created, e.g. an immutable file in a
    writable folder).  A cleanly closed WAL database on a read-only folder has
    neither, and ``mode=ro`` cannot open it (``SQLITE_CANTOPEN``: the ``-shm``
    cannot be created); then, and only when no ``-wal`` file with content
    exists (every committed row is in the main file), connections use
    ``immutable=1``, which skips locking and the WAL.  ``immutable=1`` with a
    non-empty ``-wal`` would silently miss committed rows, so that case is an
    open error instead.  An immutable connection trusts that nobody changes the
    file while it is open: true while the file cannot be written here; when it
    becomes writable every thread swaps its connection for a normal one on its
    next read (a connection generation), before this process's first write
    reaches a checkpoint (tiny probe writes stay in the WAL).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        synchronous: str = "FULL",
        busy_timeout_ms: int = 5000,
        probe_every_s: float = 1.0,
    ) -> None:
        if synchronous not in ("FULL", "NORMAL"):
            raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a parent that is a file, a path under /proc, no permission
            raise StoreOpenError(self.path, f"cannot create its folder: {exc.strerror or exc}") from None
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
        self._read_only: str | None = None  # why the store cannot be written now; None = writable
        self._read_uri: str | None = None  # URI of read connections while opened read-only; None = normal
        self._generation = 0  # bumped when read connections must be reopened (read-only <-> writable)
        self._probed_at = time.monotonic()
        self._writer: sqlite3.Connection | None = None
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

    # -- connections ----------------------------------------------------------------

    def _connect(self) -> sqlite3.Connection:
        if self._read_uri is not None:
            conn = sqlite3.connect(self._read_uri, uri=True, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA query_only = 1")
        else:
            conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            conn.execute("PRAGMA journal_mode = WAL")
            conn.execute(f"PRAGMA synchronous = {self._synchronous}")
        conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout_ms)}")
        conn.create_function("bearings_complete", 1, _bearings_complete, deterministic=True)
        return conn

    def _open_writer(self) -> sqlite3.Connection:
        """A normal (read-write) connection with the schema in place."""
        conn = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        try:
            conn.execute("PRAGMA journal_mode = WAL")
            conn.execute(f"PRAGMA synchronous = {self._synchronous}")
            conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout_ms)}")
            conn.create_function("bearings_complete", 1, _bearings_complete, deterministic=True)
            conn.executescript(_SCHEMA)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
        except BaseException:
            conn.close()
            raise
        return conn

    def _open_read_only(self, reason: str) -> None:
        """Start in read-only mode: ``mode=ro``, or ``immutable=1`` when that is the only way and safe (see class)."""
        base = self.path.absolute().as_uri()
        wal = self.path.with_name(self.path.name + "-wal")
        tried: list[str] = []
        for query in ("mode=ro", "immutable=1"):
            if query == "immutable=1" and wal.exists() and wal.stat().st_size > 0:
                tried.append("immutable=1: not used, the -wal file holds committed rows the main file lacks")
                break
            self._read_uri = f"{base}?{query}"
            try:
                probe = self._connect()
                try:
                    probe.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
                    probe.execute("SELECT 1 FROM state LIMIT 1").fetchall()  # a bearloc store, schema in place
                finally:
                    probe.close()
            except sqlite3.Error as exc:
                tried.append(f"{query}: {exc}")
                continue
            self._read_only = reason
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

    def _reader(self) -> sqlite3.Connection:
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
            conn = self._connect()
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

    # -- read-only mode -------------------------------------------------------------

    def _enter_read_only(self, reason: str) -> None:
        """Refuse writes from now on (the file became unwritable while running; connections stay as they are)."""
        if self._read_only is None:
            log.warning("store %s became read-only (%s): serving reads, refusing writes", self.path, reason)
        self._read_only = reason
        self._probed_at = time.monotonic()

    def _probe_due(self) -> bool:
        now = time.monotonic()
        if now - self._probed_at < self._probe_every_s:
            return False
        self._probed_at = now
        return True

    def _try_leave_read_only(self) -> None:
        """When a probe is due and the file looks writable: open a writer and probe-write (write lock held)."""
        if self._read_only is None or not self._probe_due():
            return
        reason = unwritable_reason(self.path)
        if reason is not None:
            self._read_only = reason
            return
        try:
            writer = self._writer or self._open_writer()
        except sqlite3.Error as exc:
            log.info("store %s still read-only: %s", self.path, exc)
            return
        try:
            writer.execute("BEGIN IMMEDIATE")
            self._probe_write(writer)
            writer.execute("COMMIT")
        except sqlite3.Error as exc:
            if writer.in_transaction:
                with suppress(sqlite3.Error):
                    writer.execute("ROLLBACK")
            if writer is not self._writer:
                writer.close()
            log.info("store %s still read-only: %s", self.path, exc)
            return
        self._writer = writer
        if self._read_uri is not None:  # opened read-only: every thread reopens a normal read connection
            self._read_uri = None
            self._generation += 1
        log.warning("store %s is writable again (was: %s): writes resume", self.path, self._read_only)
        self._read_only = None
        self._write_failure = None

    @staticmethod
    def _probe_write(conn: sqlite3.Connection) -> None:
        conn.execute(
            "INSERT INTO state (key, value) VALUES ('write_probe', ?)"
            " ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            (str(time.time()),),
        )

    def require_writable(self) -> None:
        """Raise :class:`StoreReadOnlyError` when the store is read-only (looking again when a probe is due)."""
        if self._read_only is None:
            return
        with self._write_lock:
            self._try_leave_read_only()
            if self._read_only is not None:
                raise StoreReadOnlyError(self.path, self._read_only)

    @contextmanager
    def _transaction(self) -> Iterator[sqlite3.Connection]:
        """One ``BEGIN IMMEDIATE .. COMMIT`` on the write connection; rolled back on error.

        In read-only mode it raises :class:`StoreReadOnlyError` without touching
        SQLite; a write that fails because the file just became unwritable
        switches to read-only mode and raises the same.
        """
        with self._write_lock:
            if self._closed:
                raise RuntimeError("store is closed")
            self._try_leave_read_only()
            conn = self._writer
            if self._read_only is not None or conn is None:
                raise StoreReadOnlyError(self.path, self._read_only or "no write connection")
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
                    self._enter_read_only(reason)
                    raise StoreReadOnlyError(self.path, reason) from exc
                self._write_failure = f"{type(exc).__name__}: {exc}"
                raise
            self._write_failure = None

    def check_writable(self) -> None:
        """Raise unless the store can take writes now (for readiness).

        Read-only mode: :class:`StoreReadOnlyError` until a probe (at most every
        ``probe_every_s``) finds the file writable again.  Otherwise it looks with
        ``os.access`` at most every ``probe_every_s`` (so readiness turns false
        when the file becomes unwritable even while nothing is written), and after
        a failed write (disk full) it retries one tiny write, so readiness comes
        back by itself once the cause is gone.
        """
        if self._read_only is None and self._probe_due():
            reason = unwritable_reason(self.path)
            if reason is not None:
                with self._write_lock:
                    self._enter_read_only(reason)
        self.require_writable()
        if self._write_failure is None:
            return
        with self._transaction() as conn:
            self._probe_write(conn)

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

    def pragma(self, name: str) -> Any:
        """The value of ``PRAGMA name`` on a read connection (for tests and diagnostics)."""
        if not name.isidentifier():
            raise ValueError(f"bad pragma name {name!r}")
        return self._reader().execute(f"PRAGMA {name}").fetchone()[0]

    # -- observations ---------------------------------------------------------------

    def add_observations(self, observations: Sequence[NewObservation]) -> list[int]:
        """Store ``observations`` in one transaction; returns their ids once committed."""
        now = time.time()
        rows = [
            (
                o.robot_id,
                o.t,
                now,
                int(o.bearings.shape[0]),
                _encode_bearings(o.bearings),
                None if o.position is None else float(o.position[0]),
                None if o.position is None else float(o.position[1]),
                o.cell,
                o.source,
            )
            for o in observations
        ]
        if not rows:
            return []
        with self._transaction() as conn:
            # AUTOINCREMENT hands out seq+1, seq+2, ... inside this (write-locked) transaction.
            seq = conn.execute("SELECT seq FROM sqlite_sequence WHERE name = 'observations'").fetchone()
            first = (0 if seq is None else int(seq[0])) + 1
            conn.executemany(
                "INSERT INTO observations (robot_id, t, received, n_landmarks, bearings, x, y, cell, source)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
        return list(range(first, first + len(rows)))

    def count_observations(self, *, labelled: bool | None = None) -> int:
        """How many observations are stored (all, only labelled, or only unlabelled)."""
        where = "" if labelled is None else (" WHERE cell IS NOT NULL" if labelled else " WHERE cell IS NULL")
        return int(self._reader().execute("SELECT COUNT(*) FROM observations" + where).fetchone()[0])

    def max_observation_id(self) -> int:
        """The id of the newest observation, 0 when there is none."""
        return int(self._reader().execute("SELECT COALESCE(MAX(id), 0) FROM observations").fetchone()[0])

    def list_observations(self, robot_id: str | None = None, limit: int = 100) -> list[StoredObservation]:
        """The newest ``limit`` observations (of ``robot_id`` when given), newest first."""
        sql = "SELECT id, robot_id, t, received, bearings, x, y, cell, source FROM observations"
        params: tuple[Any, ...] = ()
        if robot_id is not None:
            sql += " WHERE robot_id = ?"
            params = (robot_id,)
        sql += " ORDER BY id DESC LIMIT ?"
        out = []
        for row in self._reader().execute(sql, (*params, int(limit))):
            b = _decode_bearings(row[4])
            out.append(
                StoredObservation(
                    id=row[0],
                    robot_id=row[1],
                    t=row[2],
                    received=row[3],
                    bearings=[None if np.isnan(v) else float(v) for v in b],
                    position=None if row[5] is None else (row[5], row[6]),
                    cell=row[7],
                    source=row[8],
                )
            )
        return out

    def observation_arrays(
        self,
        n_landmarks: int,
        *,
        after_id: int = 0,
        upto_id: int | None = None,
        labelled: bool | None = None,
        complete: bool = False,
        newest: int | None = None,
        oldest: int | None = None,
    ) -> ObservationArrays:
        """Observations with ``after_id < id <= upto_id`` as arrays, oldest first.

        Args:
            n_landmarks: keep only rows of this vector length (another world's rows are skipped).
            labelled: ``True`` only labelled rows, ``False`` only unlabelled, ``None`` all.
            complete: keep only rows that see every landmark (no NaN bearing).
            newest: keep only the newest this many matching rows (``ORDER BY id DESC LIMIT``:
                SQLite stops reading after them).
            oldest: keep only the oldest this many matching rows (``ORDER BY id LIMIT``: one chunk
                of :meth:`iter_observation_arrays`).
        """
        if newest is not None and oldest is not None:
            raise ValueError("give newest or oldest, not both")
        clauses = ["id > ?", "n_landmarks = ?"]
        params: list[Any] = [after_id, n_landmarks]
        if upto_id is not None:
            clauses.append("id <= ?")
            params.append(upto_id)
        if labelled is not None:
            clauses.append("cell IS NOT NULL" if labelled else "cell IS NULL")
        if complete:
            clauses.append("bearings_complete(bearings)")
        sql = "SELECT id, bearings, cell, x, y, robot_id, t FROM observations WHERE " + " AND ".join(clauses)
        if newest is not None:
            sql = f"SELECT * FROM ({sql} ORDER BY id DESC LIMIT {int(newest)}) ORDER BY id"
        elif oldest is not None:
            sql += f" ORDER BY id LIMIT {int(oldest)}"
        else:
            sql += " ORDER BY id"
        rows = self._reader().execute(sql, params).fetchall()
        m = len(rows)
        ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=m)
        X = np.frombuffer(b"".join(r[1] for r in rows), dtype="<f8").astype(np.float64).reshape(m, n_landmarks)
        cells = np.fromiter((0 if r[2] is None else r[2] for r in rows), dtype=np.int64, count=m)
        positions = np.array(
            [(np.nan, np.nan) if r[3] is None else (r[3], r[4]) for r in rows], dtype=np.float64
        ).reshape(m, 2)
        robot_ids = [r[5] for r in rows]
        t = np.fromiter((np.nan if r[6] is None else r[6] for r in rows), dtype=np.float64, count=m)
        return ObservationArrays(ids=ids, X=X, cells=cells, positions=positions, robot_ids=robot_ids, t=t)

    def iter_observation_arrays(
        self,
        n_landmarks: int,
        *,
        chunk_rows: int,
        after_id: int = 0,
        upto_id: int | None = None,
        labelled: bool | None = None,
    ) -> Iterator[ObservationArrays]:
        """The rows :meth:`observation_arrays` would return, oldest first, in chunks of at most ``chunk_rows``.

        Memory stays bounded by one chunk whatever is stored: each chunk is its
        own ``id > last ORDER BY id LIMIT chunk_rows`` query (keyset paging on the
        primary key).  ``upto_id`` defaults to the newest id when iteration
        starts, so rows stored meanwhile are not chased.  Empty chunks are never yielded.
        """
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be at least 1, got {chunk_rows}")
        upto = self.max_observation_id() if upto_id is None else upto_id
        last = after_id
        while last < upto:
            chunk = self.observation_arrays(
                n_landmarks, after_id=last, upto_id=upto, labelled=labelled, oldest=chunk_rows
            )
            if not len(chunk):
                return
            yield chunk
            last = int(chunk.ids[-1])

    def robot_summaries(self) -> list[RobotSummary]:
        """Every robot that has stored observations, with its last time seen and count."""
        rows = self._reader().execute(
            "SELECT robot_id, MAX(received), COUNT(*) FROM observations GROUP BY robot_id ORDER BY robot_id"
        )
        return [RobotSummary(robot_id=r[0], last_seen=r[1], n_observations=r[2]) for r in rows]

    # -- model versions -------------------------------------------------------------

    def add_model(self, blob: bytes, meta: dict[str, Any], *, activate: bool) -> int:
        """Store a model version (and make it active when ``activate``) in one transaction; returns its number."""
        created = float(meta.get("created", time.time()))
        with self._transaction() as conn:
            cur = conn.execute(
                "INSERT INTO models (created, blob, meta) VALUES (?, ?, ?)", (created, blob, json.dumps(meta))
            )
            version = int(cur.lastrowid or 0)
            if activate:
                self._set_active(conn, version)
        return version

    def model_blob(self, version: int) -> bytes:
        """The npz bytes of ``version``; :class:`NotFoundError` when there is no such version."""
        row = self._reader().execute("SELECT blob FROM models WHERE version = ?", (version,)).fetchone()
        if row is None:
            raise NotFoundError(f"no model version {version}", field="version")
        return bytes(row[0])

    def model(self, version: int) -> ModelRecord:
        """Header of ``version``; :class:`NotFoundError` when there is no such version."""
        row = (
            self._reader().execute("SELECT version, created, meta FROM models WHERE version = ?", (version,)).fetchone()
        )
        if row is None:
            raise NotFoundError(f"no model version {version}", field="version")
        return ModelRecord(version=row[0], created=row[1], meta=json.loads(row[2]))

    def list_models(self) -> list[ModelRecord]:
        """Every stored version, oldest first."""
        rows = self._reader().execute("SELECT version, created, meta FROM models ORDER BY version")
        return [ModelRecord(version=r[0], created=r[1], meta=json.loads(r[2])) for r in rows]

    def delete_model(self, version: int) -> None:
        """Delete ``version`` (the caller makes sure it is not active)."""
        with self._transaction() as conn:
            cur = conn.execute("DELETE FROM models WHERE version = ?", (version,))
            if cur.rowcount == 0:
                raise NotFoundError(f"no model version {version}", field="version")

    def active_version(self) -> int | None:
        """The active version, or ``None`` when no model was ever activated."""
        row = self._reader().execute("SELECT value FROM state WHERE key = 'active'").fetchone()
        return None if row is None else int(row[0])

    def set_active(self, version: int) -> None:
        """Make ``version`` active (atomically; recorded in the activation history)."""
        with self._transaction() as conn:
            if conn.execute("SELECT 1 FROM models WHERE version = ?", (version,)).fetchone() is None:
                raise NotFoundError(f"no model version {version}", field="version")
            self._set_active(conn, version)

    @staticmethod
    def _set_active(conn: sqlite3.Connection, version: int) -> None:
        conn.execute(
            "INSERT INTO state (key, value) VALUES ('active', ?) ON CONFLICT(key) DO UPDATE SET value = excluded.value",
            (str(version),),
        )
        conn.execute("INSERT INTO activations (version, at) VALUES (?, ?)", (version, time.time()))

    def previous_active(self) -> int | None:
        """The most recently active version that still exists and is not the active one (for rollback)."""
        active = self.active_version()
        row = (
            self._reader()
            .execute(
                "SELECT a.version FROM activations a JOIN models m ON m.version = a.version"
                " WHERE a.version IS NOT ? ORDER BY a.id DESC LIMIT 1",
                (active,),
            )
            .fetchone()
        )
        return None if row is None else int(row[0])
