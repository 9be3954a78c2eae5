"""Counting what the fleet benchmark's robots got stored: the rows of robot ids with a given tag, in every site.

The replicas' stores are read directly, from outside the service: one read-only
SQLite connection per file (kept open; opening one costs about 1.5 ms here), or
one PostgreSQL connection counting in every site's schema.  A tag is the prefix
of one benchmark step's robot ids (``one-ramp2-17``: tag ``one-ramp2``), so each
step counts only its own rows.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Protocol

import psycopg
from psycopg import sql

from service.store.pg_schema import MAIN_SCHEMA, site_schema


class RowCounter(Protocol):
    """``counter(tag)``: the observations stored for robot ids ``{tag}-*`` across every site; ``close()``."""

    def __call__(self, tag: str) -> int: ...

    def close(self) -> None: ...


class _SqliteCounter:
    def __init__(self, files: list[Path]) -> None:
        self._files = files
        self._conns: list[sqlite3.Connection] = []

    def __call__(self, tag: str) -> int:
        if not self._conns:  # the files exist once the service has started
            self._conns = [sqlite3.connect(f"file:{f}?mode=ro", uri=True, timeout=5.0) for f in self._files]
        query = "SELECT COUNT(*) FROM observations WHERE robot_id LIKE ?"
        return sum(int(c.execute(query, (f"{tag}-%",)).fetchone()[0]) for c in self._conns)

    def close(self) -> None:
        for conn in self._conns:
            conn.close()
        self._conns = []


class _PostgresCounter:
    def __init__(self, url: str, schemas: list[str]) -> None:
        self._url = url
        self._schemas = schemas
        self._conn: psycopg.Connection[tuple[int]] | None = None

    def __call__(self, tag: str) -> int:
        if self._conn is None:
            self._conn = psycopg.connect(self._url, autocommit=True)
        total = 0
        for schema in self._schemas:
            table = sql.Identifier(schema, "observations")
            query = sql.SQL("SELECT COUNT(*) FROM {} WHERE robot_id LIKE %s").format(table)
            row = self._conn.execute(query, (f"{tag}-%",)).fetchone()
            total += int(row[0]) if row else 0
        return total

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None


def sqlite_counter(main_db: Path, site_ids: list[str]) -> RowCounter:
    """The counter of a SQLite deployment: the main file and ``<stem>.sites/<id>.db`` for every other site."""
    return _SqliteCounter([main_db, *(main_db.parent / f"{main_db.stem}.sites" / f"{s}.db" for s in site_ids)])


def postgres_counter(url: str, site_ids: list[str]) -> RowCounter:
    """The counter of a PostgreSQL deployment: the main schema and every other site's."""
    return _PostgresCounter(url, [MAIN_SCHEMA, *(site_schema(s) for s in site_ids)])
