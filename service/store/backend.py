"""What the queries of :mod:`service.store.repository` need of a database: the SQLite or the PostgreSQL backend.

The queries are written once, in the SQL both databases speak, with ``?``
placeholders (the PostgreSQL backend turns them into psycopg's ``%s``).  What
differs is here as a :class:`Backend` method: how a batch's new ids and a new
model's version come back, and whether the ``observations`` table has its
frame columns (an old SQLite file opened read-only may not).  Everything else
of a backend (connections, durability settings, read-only mode) stays in its
own module: :mod:`~service.store.connections` (SQLite) and
:mod:`~service.store.postgres` (PostgreSQL).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Protocol

#: the columns of one stored observation row, in the order :meth:`Backend.insert_observations` receives them
OBSERVATION_COLUMNS = "robot_id, t, received, n_landmarks, bearings, x, y, cell, source, frame, heading"


@dataclass(frozen=True)
class WriterPragmas:
    """The durability settings of the write connection, as the database reports them.

    Attributes:
        journal_mode: ``"wal"``: SQLite's journal mode of a store opened for writing; PostgreSQL always
            writes its WAL before a commit returns, so its store reports ``"wal"`` too.
        synchronous: SQLite: ``"FULL"`` (fsync the WAL at every commit) or ``"NORMAL"`` (safe against process
            kills, not power loss); ``"OFF"`` would be a bug.  PostgreSQL: the session's ``synchronous_commit``
            as the server reports it, ``"on"`` (for ``FULL``) or ``"off"`` (for ``NORMAL``).
    """

    journal_mode: str
    synchronous: str


class Cursor(Protocol):
    """The part of a DB-API cursor the queries use."""

    @property
    def rowcount(self) -> int: ...

    def fetchone(self) -> Any: ...


class Tx(Protocol):
    """A connection inside one write transaction (``sqlite3.Connection``, or psycopg's behind an adapter)."""

    def execute(self, sql: str, parameters: Sequence[Any] = ..., /) -> Cursor: ...

    def executemany(self, sql: str, parameters: Iterable[Sequence[Any]], /) -> Cursor: ...


class Backend(Protocol):
    """One database's connections as the queries use them; every database failure comes out as
    :class:`~service.store.StoreUnavailableError` (or its read-only subclass)."""

    @property
    def read_only(self) -> str | None:
        """Why the store refuses writes now, or ``None`` while it is writable."""
        ...

    def fetchall(self, sql: str, params: Sequence[Any] = ()) -> list[Any]: ...

    def fetchone(self, sql: str, params: Sequence[Any] = ()) -> Any: ...

    def transaction(self) -> AbstractContextManager[Tx]: ...

    def require_writable(self) -> None: ...

    def check_writable(self) -> None: ...

    def reader_pragma(self, name: str) -> Any: ...

    def writer_pragmas(self) -> WriterPragmas: ...

    def close(self) -> None: ...

    def frames(self) -> str:
        """The select list of an observation's frame and heading (``'world', NULL`` where the columns are missing)."""
        ...

    def insert_observations(self, tx: Tx, rows: Sequence[tuple[Any, ...]]) -> list[int]:
        """Insert ``rows`` (:data:`OBSERVATION_COLUMNS`) inside ``tx``; their new ids, in order."""
        ...

    def insert_model(self, tx: Tx, created: float, blob: bytes, meta: str) -> int:
        """Insert one model version inside ``tx``; its new version number."""
        ...
