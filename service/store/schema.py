"""The SQLite schema and the bearings blob format (shared by the connections and the queries).

Bearings are stored as little-endian float64 blobs, radians, NaN for an unseen
landmark: ``n_landmarks * 8`` bytes per row, so a batch of rows of one length
decodes with one ``np.frombuffer``.
"""

from __future__ import annotations

import math
import sqlite3
import struct

import numpy as np
from numpy.typing import NDArray

#: ``PRAGMA user_version`` of a store this code writes (2: observations keep their frame and heading)
SCHEMA_VERSION = 2

SCHEMA = """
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
    source      TEXT    NOT NULL,
    frame       TEXT    NOT NULL DEFAULT 'world',
    heading     REAL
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
CREATE TABLE IF NOT EXISTS sites (
    id       TEXT PRIMARY KEY,
    document TEXT NOT NULL,
    file     TEXT NOT NULL,
    created  REAL NOT NULL
);
"""


#: columns added to ``observations`` after the first schema, with their definitions (added by :func:`migrate`)
ADDED_COLUMNS: tuple[tuple[str, str], ...] = (("frame", "TEXT NOT NULL DEFAULT 'world'"), ("heading", "REAL"))


def observation_columns(conn: sqlite3.Connection) -> set[str]:
    """The column names of the ``observations`` table on ``conn``."""
    return {row[1] for row in conn.execute("PRAGMA table_info(observations)").fetchall()}


def migrate(conn: sqlite3.Connection) -> None:
    """Bring a store written by an older schema up to :data:`SCHEMA_VERSION` (inside the caller's writer, after
    :data:`SCHEMA`): the ``observations`` columns it lacks are added, every existing row world-frame without a
    heading (what the older code meant).  Idempotent; the rows and models stay as they are."""
    have = observation_columns(conn)
    for name, definition in ADDED_COLUMNS:
        if name not in have:
            conn.execute(f"ALTER TABLE observations ADD COLUMN {name} {definition}")


def encode_bearings(b: NDArray[np.float64]) -> bytes:
    """``(n_landmarks,)`` radians (NaN = unseen) -> the stored blob of ``8 * n_landmarks`` bytes."""
    return np.ascontiguousarray(b, dtype="<f8").tobytes()


def decode_bearings(blob: bytes) -> NDArray[np.float64]:
    """A stored blob -> ``(n_landmarks,)`` radians, NaN where unseen (a fresh, writable array)."""
    return np.frombuffer(blob, dtype="<f8").astype(np.float64)


def bearings_complete(blob: bytes | None) -> int:
    """SQL function ``bearings_complete(bearings)``: 1 when every bearing of the blob is a number (no NaN = unseen).

    Registered on every connection so "the newest complete observations" is one
    ``WHERE .. ORDER BY id DESC LIMIT n`` query that stops after ``n`` matches.
    """
    if not isinstance(blob, bytes) or len(blob) % 8:
        return 0
    return int(not any(math.isnan(v) for (v,) in struct.iter_unpack("<d", blob)))
