"""Site leases in the PostgreSQL database: which replica owns which site, until when (the database's clock).

One table in the main schema, ``site_leases(site, owner, expires_at)``.  A
replica claims a site, or renews its own lease, with one statement that
succeeds only when the row is absent, already its own, or expired
(``expires_at < now()``); so two replicas never hold one site's lease at once,
whatever their clocks say.  A lease is released by deleting its row.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import psycopg

from service.settings import Settings
from service.store.errors import StoreOpenError
from service.store.postgres import MAIN_SCHEMA

log = logging.getLogger("bearloc.cluster")

#: how long connecting and each lease statement may take, seconds (a hung database must not hold the lease loop)
STATEMENT_TIMEOUT_S = 2.0
#: the advisory lock that serialises creating the table (two replicas starting at once)
_CREATE_LOCK = 0x6265_6172_6C6F_63  # "bearloc"

_TABLE = f'"{MAIN_SCHEMA}".site_leases'
_CLAIM = f"""
INSERT INTO {_TABLE} AS l (site, owner, expires_at) VALUES (%s, %s, now() + %s * interval '1 second')
ON CONFLICT (site) DO UPDATE SET owner = excluded.owner, expires_at = excluded.expires_at
WHERE l.owner = excluded.owner OR l.expires_at < now()
RETURNING owner
"""


@contextmanager
def starting_alone(settings: Settings) -> Iterator[None]:
    """Hold the start-up advisory lock of the database (replicas started at once would otherwise race to create
    the same schemas and register the same sites)."""
    assert settings.store.url is not None
    try:
        conn = psycopg.connect(settings.store.url.get_secret_value(), autocommit=True, connect_timeout=10)
    except psycopg.Error as e:
        raise StoreOpenError("the PostgreSQL server", str(e).strip()) from e
    with conn:
        conn.execute("SELECT pg_advisory_lock(%s)", (_CREATE_LOCK + 1,))
        try:
            yield
        finally:
            conn.execute("SELECT pg_advisory_unlock(%s)", (_CREATE_LOCK + 1,))


@dataclass(frozen=True)
class Lease:
    """One row: the site's owner and how many seconds its lease has left (negative: expired)."""

    owner: str
    left_s: float


class Leases:
    """The lease table over one connection of its own (autocommit), reopened after a failure (at once, and the
    statement run again, when it had died)."""

    def __init__(self, url: str, owner: str, lease_s: float) -> None:
        self._url = url
        self.owner = owner
        self._lease_s = lease_s
        self._conn: psycopg.Connection[tuple[object, ...]] | None = None

    def _connection(self) -> psycopg.Connection[tuple[object, ...]]:
        if self._conn is None or self._conn.closed:
            timeout_ms = int(STATEMENT_TIMEOUT_S * 1000)
            self._conn = psycopg.connect(
                self._url,
                autocommit=True,
                connect_timeout=max(1, int(STATEMENT_TIMEOUT_S)),
                options=f"-c statement_timeout={timeout_ms} -c lock_timeout={timeout_ms}",
            )
        return self._conn

    def _reset(self) -> None:
        conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception as e:
                log.debug("cluster: closing the lease connection: %s", e)

    def ensure_table(self) -> None:
        """Create the table when it is missing (serialised: replicas may start at once)."""
        conn = self._connection()
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_CREATE_LOCK,))
            conn.execute(
                f"CREATE TABLE IF NOT EXISTS {_TABLE} "
                "(site text PRIMARY KEY, owner text NOT NULL, expires_at timestamptz NOT NULL)"
            )

    def _execute(self, query: str, params: tuple[object, ...] = ()) -> psycopg.Cursor[tuple[object, ...]]:
        """One statement; once more on a new connection when the connection had died (the server restarted while
        it sat idle: every statement here may safely run twice).  Raises ``psycopg.Error`` otherwise."""
        for attempt in (1, 2):
            conn = self._connection()
            try:
                return conn.execute(query, params)
            except psycopg.Error as e:
                self._reset()
                if attempt == 2 or not (isinstance(e, psycopg.OperationalError) and conn.closed):
                    raise
        raise AssertionError("unreachable")

    def all(self) -> dict[str, Lease]:
        """Every lease, by site.  Raises ``psycopg.Error`` when the database does not answer."""
        rows = self._execute(f"SELECT site, owner, extract(epoch FROM expires_at - now()) FROM {_TABLE}").fetchall()
        return {str(site): Lease(str(owner), float(left)) for site, owner, left in rows}  # type: ignore[arg-type]

    def claim(self, site: str) -> bool:
        """Claim or renew the lease of ``site`` for ``lease_s`` seconds; whether this replica holds it now."""
        row = self._execute(_CLAIM, (site, self.owner, self._lease_s)).fetchone()
        return row is not None and row[0] == self.owner

    def release(self, sites: list[str]) -> None:
        """Delete this replica's leases of ``sites`` (another replica may claim them at once)."""
        if sites:
            self._execute(f"DELETE FROM {_TABLE} WHERE owner = %s AND site = ANY(%s)", (self.owner, sites))

    def close(self) -> None:
        self._reset()
