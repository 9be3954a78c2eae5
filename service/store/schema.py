"""The SQLite schema and the bearings blob format (shared by the connections and the queries).

Bearings are stored as little-endian float64 blobs, radians, NaN for an unseen
landmark: ``n_landmarks * 8`` bytes per row, so a batch of rows of one length
decodes with one ``np.frombuffer``.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numpy.typing import NDArray

#: ``PRAGMA user_version`` of a store this code writes
SCHEMA_VERSION = 1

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
CREATE TABLE IF NOT EXISTS sites (
    id       TEXT PRIMARY KEY,
    document TEXT NOT NULL,
    file     TEXT NOT NULL,
    created  REAL NOT NULL
);
"""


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
