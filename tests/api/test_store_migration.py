"""A store file written by the first schema (no frame, no heading) opens, keeps its data and is migrated.

SQLite only: old files exist only for SQLite; the PostgreSQL store began with the current schema
(:data:`~service.store.SCHEMA_VERSION`, recorded in its ``state`` table).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

import numpy as np

from service import wire
from service.core.world import paper_world
from service.engine import Engine
from service.store import SCHEMA_VERSION, NewObservation, Store
from service.store.schema import encode_bearings
from tests.api.servers import settings_for, survey

# the observations table and the rest as the first schema (user_version 1) wrote them
SCHEMA_V1 = """
CREATE TABLE observations (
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
CREATE INDEX observations_robot ON observations (robot_id, id);
CREATE INDEX observations_labelled ON observations (id) WHERE cell IS NOT NULL;
CREATE TABLE models (version INTEGER PRIMARY KEY AUTOINCREMENT, created REAL NOT NULL, blob BLOB NOT NULL,
                     meta TEXT NOT NULL);
CREATE TABLE activations (id INTEGER PRIMARY KEY AUTOINCREMENT, version INTEGER NOT NULL, at REAL NOT NULL);
CREATE TABLE state (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE sites (id TEXT PRIMARY KEY, document TEXT NOT NULL, file TEXT NOT NULL, created REAL NOT NULL);
PRAGMA user_version = 1;
"""


def cell_of(p: dict[str, float]) -> int:
    """The 1-based cell of a position (what ingest stored with every labelled row)."""
    return int(paper_world().cell_of([[p["x"], p["y"]]])[0])


def old_store(path: Path, rows: list[dict[str, object]]) -> None:
    """A WAL database of the first schema holding ``rows`` (survey dicts: bearings and a position)."""
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA journal_mode = WAL")
    conn.executescript(SCHEMA_V1)
    for i, row in enumerate(rows):
        p = row["position"]
        assert isinstance(p, dict)
        b = np.asarray(row["bearings"], dtype=np.float64)
        conn.execute(
            "INSERT INTO observations (robot_id, t, received, n_landmarks, bearings, x, y, cell, source)"
            " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            ("old", float(i), 1000.0 + i, 4, encode_bearings(b), p["x"], p["y"], cell_of(p), "rest"),
        )
    conn.commit()
    conn.close()


def test_a_file_of_the_first_schema_opens_keeps_its_rows_and_takes_frames(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    rows = survey(2)
    old_store(db, rows)
    store = Store(db)
    try:
        assert store.pragma("user_version") == SCHEMA_VERSION == 2
        kept = store.list_observations(limit=1000)
        assert len(kept) == len(rows) and {(o.frame, o.heading) for o in kept} == {("world", None)}
        assert [o.t for o in reversed(kept)] == [float(i) for i in range(len(rows))]
        assert kept[-1].bearings == rows[0]["bearings"] and kept[-1].received == 1000.0
        store.add_observations([NewObservation("new", None, np.zeros(4), (1.0, 1.0), 4, "rest", "robot", 0.5)])
        (newest,) = store.list_observations(robot_id="new")
        assert (newest.frame, newest.heading) == ("robot", 0.5)
        arrays = store.observation_arrays(4)
        assert arrays.robot.tolist() == [False] * len(rows) + [True]
        assert np.isnan(arrays.headings[:-1]).all() and arrays.headings[-1] == 0.5
    finally:
        store.close()
    again = Store(db)  # the migration is done once: a second open changes nothing
    try:
        assert again.count_observations() == len(rows) + 1
    finally:
        again.close()


def test_a_migrated_file_trains_every_part(tmp_path: Path) -> None:
    db = tmp_path / "old.db"
    old_store(db, survey(12))
    settings = settings_for(db, graph={"enabled": False})
    store = Store(db)
    engine = Engine(store, settings)
    engine.start()
    try:
        trained = engine.train(wire.TrainRequest())
        assert trained.parts == ["cells", "robot_cells", "geometric"] and trained.n_observations == 12 * 15
    finally:
        engine.close()
        store.close()
