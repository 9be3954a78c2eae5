"""The PostgreSQL store's tables and schema names (see :mod:`service.store.postgres`).

The same tables as the SQLite file (:mod:`service.store.schema`): identity
columns for AUTOINCREMENT, ``bytea`` for blobs, ``double precision`` for
``REAL``, ``COLLATE "C"`` on the text columns the queries order by (byte order,
as SQLite compares), and the SQL function ``bearings_complete`` in each schema.
"""

from __future__ import annotations

import hashlib

#: the schema of the main store (site registry and the shipped site's data)
MAIN_SCHEMA = "bearloc"
#: PostgreSQL truncates identifiers longer than this (bytes)
_MAX_IDENTIFIER = 63

DDL = (
    """CREATE TABLE IF NOT EXISTS observations (
        id          BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        robot_id    TEXT COLLATE "C" NOT NULL,
        t           DOUBLE PRECISION,
        received    DOUBLE PRECISION NOT NULL,
        n_landmarks INTEGER NOT NULL,
        bearings    BYTEA NOT NULL,
        x           DOUBLE PRECISION,
        y           DOUBLE PRECISION,
        cell        INTEGER,
        source      TEXT NOT NULL,
        frame       TEXT NOT NULL DEFAULT 'world',
        heading     DOUBLE PRECISION)""",
    "CREATE INDEX IF NOT EXISTS observations_robot ON observations (robot_id, id)",
    "CREATE INDEX IF NOT EXISTS observations_labelled ON observations (id) WHERE cell IS NOT NULL",
    """CREATE TABLE IF NOT EXISTS models (
        version BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        created DOUBLE PRECISION NOT NULL,
        blob    BYTEA NOT NULL,
        meta    TEXT NOT NULL)""",
    """CREATE TABLE IF NOT EXISTS activations (
        id      BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
        version BIGINT NOT NULL,
        at      DOUBLE PRECISION NOT NULL)""",
    "CREATE TABLE IF NOT EXISTS state (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE IF NOT EXISTS sites (
        id       TEXT COLLATE "C" PRIMARY KEY,
        document TEXT NOT NULL,
        file     TEXT NOT NULL,
        created  DOUBLE PRECISION NOT NULL)""",
    # 1 when no 8-byte little-endian float64 of the blob is a NaN (exponent all ones, mantissa not zero)
    """CREATE OR REPLACE FUNCTION bearings_complete(b BYTEA) RETURNS BOOLEAN
        LANGUAGE sql IMMUTABLE STRICT PARALLEL SAFE AS $$
        SELECT length(b) % 8 = 0 AND NOT EXISTS (
            SELECT 1 FROM generate_series(0, length(b) / 8 - 1) AS i
            WHERE get_byte(b, 8 * i + 7) & 127 = 127 AND get_byte(b, 8 * i + 6) & 240 = 240
              AND (get_byte(b, 8 * i + 6) & 15 <> 0 OR substring(b FROM 8 * i + 1 FOR 6) <> '\\x000000000000'::bytea))
        $$""",
)


def site_schema(site_id: str) -> str:
    """The schema of a site's data: ``site_<id>``, or ``site_<id prefix>_<hash>`` when that would be longer
    than PostgreSQL keeps (63 bytes; a truncated name could collide with another site's)."""
    name = f"site_{site_id}"
    if len(name.encode()) <= _MAX_IDENTIFIER:
        return name
    return f"site_{site_id[:44]}_{hashlib.sha256(site_id.encode()).hexdigest()[:12]}"
