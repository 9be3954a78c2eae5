"""The store's queries: observations, model versions, activations and robot summaries.

:class:`Store` is what the rest of the service holds.  It owns a backend (see
:mod:`service.store.backend`): the SQLite
:class:`~service.store.connections.Connections` (writer, readers, read-only
mode) or, built by :meth:`Store.postgresql`, the PostgreSQL
:class:`~service.store.postgres.PgConnections`, and speaks SQL through it only:
reads are one query each on a read connection, writes one transaction each on
the writer.  The queries are the same for both databases.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from service.core.errors import NotFoundError
from service.store.backend import Backend, Tx, WriterPragmas
from service.store.connections import Connections
from service.store.errors import StoreOpenError
from service.store.records import (
    ModelRecord,
    NewObservation,
    ObservationArrays,
    RobotSummary,
    SiteRecord,
    StoredObservation,
)
from service.store.schema import decode_bearings, encode_bearings


class Store:
    """The store (SQLite by default, PostgreSQL by :meth:`postgresql`); safe to share between threads; :meth:`close`
    when done.

    Read-only mode (see :mod:`service.store.connections`): when the file (or its
    folder) cannot be written, at open time or later, the store keeps answering
    reads and refuses every write with :class:`~service.store.StoreReadOnlyError`
    before SQLite is asked to write, so the file stays byte-identical.  At most
    every ``probe_every_s`` a write attempt or :meth:`check_writable` (readiness)
    looks again and leaves read-only mode once the file can be written.
    (PostgreSQL: a server that refuses writes, a standby, see :mod:`service.store.postgres`.)

    Every database failure comes out as :class:`~service.store.StoreUnavailableError`
    (503); an unknown model version as :class:`~service.core.errors.NotFoundError`.

    Args:
        path: the database file; its folder is created when missing.
        synchronous: ``"FULL"`` (default: acknowledged rows survive power loss)
            or ``"NORMAL"`` (faster; still survive a killed process).
        busy_timeout_ms: how long a statement waits for a lock held by another process.
        probe_every_s: at most how often read-only mode looks again whether the file is writable.

    Attributes:
        path: the SQLite file; ``None`` for a PostgreSQL store.
        schema: the PostgreSQL schema of the store's tables; ``None`` for a SQLite store.
        location: where the data is, for messages (the file, or the server, database and schema).

    Raises:
        ValueError: ``synchronous`` is neither ``"FULL"`` nor ``"NORMAL"``.
        StoreOpenError: the file can be neither opened for writing nor read (one line says why).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        synchronous: str = "FULL",
        busy_timeout_ms: int = 5000,
        probe_every_s: float = 1.0,
    ) -> None:
        _check_synchronous(synchronous)
        file = Path(path)
        try:
            file.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a parent that is a file, a path under /proc, no permission
            raise StoreOpenError(file, f"cannot create its folder: {exc.strerror or exc}") from None
        self.path: Path | None = file
        self.schema: str | None = None
        self.location = str(file)
        self._db: Backend = Connections(
            file, synchronous=synchronous, busy_timeout_ms=busy_timeout_ms, probe_every_s=probe_every_s
        )

    @classmethod
    def postgresql(
        cls,
        url: str,
        *,
        schema: str,
        synchronous: str = "FULL",
        busy_timeout_ms: int = 5000,
        probe_every_s: float = 1.0,
    ) -> Store:
        """A store in the PostgreSQL database ``url`` (``postgresql://user@host:port/db``), its tables in ``schema``
        (created when missing).  ``synchronous`` sets ``synchronous_commit`` (``FULL``: ``on``, ``NORMAL``: ``off``),
        ``busy_timeout_ms`` the ``lock_timeout`` a write waits for another writer of the same schema.

        Raises:
            StoreOpenError: the server cannot be reached, or refuses the schema (the server's reason).
        """
        from service.store.postgres import PgConnections  # psycopg is loaded only by a PostgreSQL store

        _check_synchronous(synchronous)
        store = cls.__new__(cls)
        db = PgConnections(
            url, schema=schema, synchronous=synchronous, busy_timeout_ms=busy_timeout_ms, probe_every_s=probe_every_s
        )
        store.path = None
        store.schema = schema
        store.location = db.location
        store._db = db
        return store

    # -- state, readiness, diagnostics ----------------------------------------------

    @property
    def read_only(self) -> str | None:
        """Why the store refuses writes now (read-only mode), or ``None`` while it is writable."""
        return self._db.read_only

    def require_writable(self) -> None:
        """Raise :class:`~service.store.StoreReadOnlyError` when the store is read-only (looking again when due).

        Called before expensive work whose result must be stored (training, activation).
        """
        self._db.require_writable()

    def check_writable(self) -> None:
        """Raise unless the store can take writes now (readiness); see :meth:`Connections.check_writable`."""
        self._db.check_writable()

    def pragma(self, name: str) -> Any:
        """The value of ``PRAGMA name`` on a read connection (for tests and diagnostics); PostgreSQL: ``SHOW name``."""
        return self._db.reader_pragma(name)

    def pragmas(self) -> WriterPragmas:
        """The write connection's durability settings (journal mode, ``synchronous``), as SQLite reports them
        (PostgreSQL: ``"wal"`` and ``synchronous_commit``, see :class:`~service.store.WriterPragmas`).

        Raises :class:`~service.store.StoreReadOnlyError` when the store was opened
        read-only and has no write connection yet.
        """
        return self._db.writer_pragmas()

    def close(self) -> None:
        """Close every connection (the WAL is checkpointed by SQLite on the last close, when it can write)."""
        self._db.close()

    # -- observations ---------------------------------------------------------------

    def add_observations(self, observations: Sequence[NewObservation]) -> list[int]:
        """Store ``observations`` in one transaction; returns their ids once committed (empty in, empty out)."""
        now = time.time()
        rows = [
            (
                o.robot_id,
                o.t,
                now,
                int(o.bearings.shape[0]),
                encode_bearings(o.bearings),
                None if o.position is None else float(o.position[0]),
                None if o.position is None else float(o.position[1]),
                o.cell,
                o.source,
                o.frame,
                o.heading,
            )
            for o in observations
        ]
        if not rows:
            return []
        with self._db.transaction() as conn:
            return self._db.insert_observations(conn, rows)

    def count_observations(self, *, labelled: bool | None = None) -> int:
        """How many observations are stored (all, only labelled, or only unlabelled)."""
        where = "" if labelled is None else (" WHERE cell IS NOT NULL" if labelled else " WHERE cell IS NULL")
        return int(self._db.fetchone("SELECT COUNT(*) FROM observations" + where)[0])

    def max_observation_id(self) -> int:
        """The id of the newest observation, 0 when there is none."""
        return int(self._db.fetchone("SELECT COALESCE(MAX(id), 0) FROM observations")[0])

    def list_observations(self, robot_id: str | None = None, limit: int = 100) -> list[StoredObservation]:
        """The newest ``limit`` observations (of ``robot_id`` when given), newest first."""
        sql = f"SELECT id, robot_id, t, received, bearings, x, y, cell, source, {self._db.frames()} FROM observations"
        params: tuple[Any, ...] = ()
        if robot_id is not None:
            sql += " WHERE robot_id = ?"
            params = (robot_id,)
        sql += " ORDER BY id DESC LIMIT ?"
        out = []
        for row in self._db.fetchall(sql, (*params, int(limit))):
            b = decode_bearings(row[4])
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
                    frame=row[9],
                    heading=row[10],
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
        frame: str | None = None,
        positioned: bool = False,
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
            frame: keep only rows of this frame (``"world"`` or ``"robot"``); ``None``: every frame.
            positioned: keep only rows with a true position.

        Returns:
            ``m`` rows: ``X`` is ``(m, n_landmarks)`` radians (see :class:`ObservationArrays`).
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
        frames = self._db.frames()
        if frame is not None:
            clauses.append("frame = ?" if frames == "frame, heading" else "'world' = ?")
            params.append(frame)
        if positioned:
            clauses.append("x IS NOT NULL")
        sql = f"SELECT id, bearings, cell, x, y, robot_id, t, {frames} FROM observations WHERE " + " AND ".join(clauses)
        if newest is not None:
            sql = f"SELECT * FROM ({sql} ORDER BY id DESC LIMIT {int(newest)}) AS newest ORDER BY id"
        elif oldest is not None:
            sql += f" ORDER BY id LIMIT {int(oldest)}"
        else:
            sql += " ORDER BY id"
        rows = self._db.fetchall(sql, params)
        m = len(rows)
        ids = np.fromiter((r[0] for r in rows), dtype=np.int64, count=m)
        X = np.frombuffer(b"".join(r[1] for r in rows), dtype="<f8").astype(np.float64).reshape(m, n_landmarks)
        cells = np.fromiter((0 if r[2] is None else r[2] for r in rows), dtype=np.int64, count=m)
        positions = np.array(
            [(np.nan, np.nan) if r[3] is None else (r[3], r[4]) for r in rows], dtype=np.float64
        ).reshape(m, 2)
        robot_ids = [r[5] for r in rows]
        t = np.fromiter((np.nan if r[6] is None else r[6] for r in rows), dtype=np.float64, count=m)
        robot = np.fromiter((r[7] == "robot" for r in rows), dtype=np.bool_, count=m)
        headings = np.fromiter((np.nan if r[8] is None else r[8] for r in rows), dtype=np.float64, count=m)
        return ObservationArrays(
            ids=ids, X=X, cells=cells, positions=positions, robot_ids=robot_ids, t=t, robot=robot, headings=headings
        )

    def iter_observation_arrays(
        self,
        n_landmarks: int,
        *,
        chunk_rows: int,
        after_id: int = 0,
        upto_id: int | None = None,
        labelled: bool | None = None,
        frame: str | None = None,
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
                n_landmarks, after_id=last, upto_id=upto, labelled=labelled, oldest=chunk_rows, frame=frame
            )
            if not len(chunk):
                return
            yield chunk
            last = int(chunk.ids[-1])

    def robot_summaries(self) -> list[RobotSummary]:
        """Every robot that has stored observations, with its last time seen and count, by name."""
        rows = self._db.fetchall(
            "SELECT robot_id, MAX(received), COUNT(*) FROM observations GROUP BY robot_id ORDER BY robot_id"
        )
        return [RobotSummary(robot_id=r[0], last_seen=r[1], n_observations=r[2]) for r in rows]

    # -- model versions -------------------------------------------------------------

    def add_model(self, blob: bytes, meta: dict[str, Any], *, activate: bool) -> int:
        """Store a model version (and make it active when ``activate``) in one transaction; returns its number."""
        created = float(meta.get("created", time.time()))
        with self._db.transaction() as conn:
            version = self._db.insert_model(conn, created, blob, json.dumps(meta))
            if activate:
                _set_active(conn, version)
        return version

    def model_blob(self, version: int) -> bytes:
        """The npz bytes of ``version``; :class:`NotFoundError` when there is no such version."""
        row = self._db.fetchone("SELECT blob FROM models WHERE version = ?", (version,))
        if row is None:
            raise NotFoundError(f"no model version {version}", field="version")
        return bytes(row[0])

    def model(self, version: int) -> ModelRecord:
        """Header of ``version``; :class:`NotFoundError` when there is no such version."""
        row = self._db.fetchone("SELECT version, created, meta FROM models WHERE version = ?", (version,))
        if row is None:
            raise NotFoundError(f"no model version {version}", field="version")
        return ModelRecord(version=row[0], created=row[1], meta=json.loads(row[2]))

    def list_models(self) -> list[ModelRecord]:
        """Every stored version, oldest first."""
        rows = self._db.fetchall("SELECT version, created, meta FROM models ORDER BY version")
        return [ModelRecord(version=r[0], created=r[1], meta=json.loads(r[2])) for r in rows]

    def delete_model(self, version: int) -> None:
        """Delete ``version`` (the caller makes sure it is not active); :class:`NotFoundError` when there is none."""
        with self._db.transaction() as conn:
            cur = conn.execute("DELETE FROM models WHERE version = ?", (version,))
            if cur.rowcount == 0:
                raise NotFoundError(f"no model version {version}", field="version")

    # -- activations ----------------------------------------------------------------

    def active_version(self) -> int | None:
        """The active version, or ``None`` when no model was ever activated."""
        row = self._db.fetchone("SELECT value FROM state WHERE key = 'active'")
        return None if row is None else int(row[0])

    def set_active(self, version: int) -> None:
        """Make ``version`` active (atomically; recorded in the activation history)."""
        with self._db.transaction() as conn:
            if conn.execute("SELECT 1 FROM models WHERE version = ?", (version,)).fetchone() is None:
                raise NotFoundError(f"no model version {version}", field="version")
            _set_active(conn, version)

    def previous_active(self) -> int | None:
        """The most recently active version that still exists and is not the active one (for rollback)."""
        active = self.active_version()
        sql = "SELECT a.version FROM activations a JOIN models m ON m.version = a.version"
        if active is None:
            row = self._db.fetchone(sql + " ORDER BY a.id DESC LIMIT 1")
        else:
            row = self._db.fetchone(sql + " WHERE a.version <> ? ORDER BY a.id DESC LIMIT 1", (active,))
        return None if row is None else int(row[0])

    # -- site documents (kept in the main store; each site's data lives in the file it names) --------

    def list_sites(self) -> list[SiteRecord]:
        """Every registered site, in the order they were added."""
        rows = self._db.fetchall("SELECT id, document, file FROM sites ORDER BY created, id")
        return [SiteRecord(site_id=r[0], document=json.loads(r[1]), file=r[2]) for r in rows]

    def add_site(self, site_id: str, document: dict[str, Any], file: str) -> None:
        """Register a site: its document and the file of its data (``""`` = this store's own file)."""
        with self._db.transaction() as conn:
            conn.execute(
                "INSERT INTO sites (id, document, file, created) VALUES (?, ?, ?, ?)",
                (site_id, json.dumps(document), file, time.time()),
            )

    def delete_site(self, site_id: str) -> None:
        """Forget a registered site (its data file is the caller's); :class:`NotFoundError` when there is none."""
        with self._db.transaction() as conn:
            if conn.execute("DELETE FROM sites WHERE id = ?", (site_id,)).rowcount == 0:
                raise NotFoundError(f"unknown site {site_id!r}", field="site")


def _check_synchronous(synchronous: str) -> None:
    if synchronous not in ("FULL", "NORMAL"):
        raise ValueError(f"synchronous must be FULL or NORMAL, got {synchronous!r}")


def _set_active(conn: Tx, version: int) -> None:
    """Record ``version`` as active and in the activation history (inside the caller's transaction)."""
    conn.execute(
        "INSERT INTO state (key, value) VALUES ('active', ?) ON CONFLICT(key) DO UPDATE SET value = excluded.value",
        (str(version),),
    )
    conn.execute("INSERT INTO activations (version, at) VALUES (?, ?)", (version, time.time()))
