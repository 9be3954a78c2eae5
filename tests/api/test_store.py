"""The store and the snapshot format, without a server.

The tests that take ``make_store`` run on both backends (SQLite and a temporary
PostgreSQL cluster, see ``tests/api/conftest.py``); the others are about one
backend and say which in their name.
"""

from __future__ import annotations

import io
import sqlite3
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from client.local import free_port
from service import wire
from service.core.errors import BearlocError, InvalidInputError, NotFoundError
from service.engine import Engine
from service.snapshot import Snapshot
from service.store import NewObservation, Store, StoreOpenError, StoreUnavailableError, WriterPragmas
from tests.api.servers import ThreadServer, settings_for, survey, walk

MakeStore = Callable[..., Store]


def _obs(i: int, cell: int | None = None) -> NewObservation:
    return NewObservation("r", float(i), np.array([0.1, np.nan, -3.0, 3.1]), None, cell, "test")


@pytest.mark.parametrize("synchronous", ["FULL", "NORMAL"])
def test_the_writer_runs_wal_with_the_configured_synchronous(
    make_store: MakeStore, backend: str, synchronous: str
) -> None:
    """The WRITE connection's durability (the only one that commits): WAL, and FULL or NORMAL as configured
    (PostgreSQL: always its WAL, and ``synchronous_commit`` on or off).

    A writer opened with ``synchronous = OFF`` would lose acknowledged rows on
    power loss; this fails on it even when the read connections are right.
    """
    store = make_store("a", synchronous=synchronous)
    store.add_observations([_obs(0)])  # the writer has committed: its settings are the ones in use
    if backend == "sqlite":
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous=synchronous)
        assert store.pragma("journal_mode") == "wal"  # the readers read the same WAL database
    else:
        commit = {"FULL": "on", "NORMAL": "off"}[synchronous]
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous=commit)
        assert store.pragma("synchronous_commit") == commit


def test_a_locked_store_is_a_store_unavailable_error_and_readiness_recovers(
    make_store: MakeStore, backend: str
) -> None:
    """A write that the database refuses (another process holds the store's write lock) comes out as the core's
    503 error with the database's reason, not as ``sqlite3`` or ``psycopg``; readiness stays false until a write
    goes through again."""
    store = make_store(busy_timeout_ms=50)
    if backend == "sqlite":
        assert store.path is not None
        other: Any = sqlite3.connect(store.path, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")  # another process holds the write lock
        reason = "database is locked"
    else:
        import psycopg

        other = psycopg.connect(store._db._conninfo, autocommit=True)  # type: ignore[attr-defined]
        other.execute("BEGIN")
        other.execute("SELECT pg_advisory_xact_lock(%s)", (store._db._lock_key,))  # type: ignore[attr-defined]
        reason = "canceling statement due to lock timeout"
    try:
        with pytest.raises(StoreUnavailableError) as refused:
            store.add_observations([_obs(0)])
        assert isinstance(refused.value, BearlocError) and refused.value.status == 503
        assert refused.value.reason == reason
        assert str(refused.value) == f"store unavailable: {reason}"
        with pytest.raises(StoreUnavailableError):
            store.check_writable()
        assert store.count_observations() == 0  # reads go on meanwhile
        other.execute("ROLLBACK")
        store.check_writable()  # the lock is gone: ready again, by itself
        assert store.add_observations([_obs(1)]) == [1]
    finally:
        other.close()


def test_sqlite_a_file_that_is_not_a_store_refuses_to_open_with_one_clear_line(tmp_path: Path) -> None:
    db = tmp_path / "s.db"
    db.write_bytes(b"this is not an SQLite database, not even close" * 100)
    with pytest.raises(StoreOpenError) as refused:
        Store(db)
    assert str(refused.value).startswith(f"cannot open the store {db}: ")
    assert refused.value.status == 503 and refused.value.path == db


def test_postgresql_a_server_that_cannot_be_reached_refuses_to_open_with_one_clear_line() -> None:
    port = free_port()  # nothing listens there
    with pytest.raises(StoreOpenError) as refused:
        Store.postgresql(f"postgresql://someone:secret@127.0.0.1:{port}/db", schema="s")
    where = f"postgresql://someone@127.0.0.1:{port}/db schema s"  # never the password
    assert refused.value.status == 503 and refused.value.path == where
    message = str(refused.value)
    assert message.startswith(f"cannot open the store {where}: connection failed: ")
    assert "Connection refused" in message and "\n" not in message and "secret" not in message


def test_a_store_failure_answers_rest_503_store_unavailable_with_retry_after(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The REST edge has one translation for the store's errors: the core family's status, type and message."""
    with ThreadServer(settings_for(tmp_path / "bearloc.db")) as server:

        def broken() -> object:
            raise StoreUnavailableError("disk I/O error")

        monkeypatch.setattr(server.runtime.engine, "list_models", broken)
        with httpx.Client(base_url=server.base_url, timeout=30.0) as c:
            r = c.get("/models")
    assert r.status_code == 503 and r.headers["retry-after"] == "5"
    assert r.json() == {
        "detail": [{"loc": ["body"], "msg": "store unavailable: disk I/O error", "type": "store_unavailable"}]
    }


def test_observations_round_trip_with_ids(make_store: MakeStore) -> None:
    store = make_store()
    assert store.add_observations([_obs(0), _obs(1, cell=3)]) == [1, 2]
    assert store.add_observations([_obs(2)]) == [3]
    rows = store.list_observations()
    assert [r.id for r in rows] == [3, 2, 1]
    assert rows[0].bearings == [0.1, None, -3.0, 3.1]
    arrays = store.observation_arrays(4, labelled=True)
    assert arrays.ids.tolist() == [2] and arrays.cells.tolist() == [3]
    assert np.isnan(arrays.X[0, 1]) and arrays.X[0, 0] == 0.1
    assert store.observation_arrays(4, after_id=1).ids.tolist() == [2, 3]
    assert store.observation_arrays(4, newest=2).ids.tolist() == [2, 3]
    store.close()


def test_a_failing_batch_stores_nothing(make_store: MakeStore, backend: str) -> None:
    store = make_store()
    bad = NewObservation(None, None, np.zeros(4), None, None, "test")  # type: ignore[arg-type]  # NOT NULL
    message = "NOT NULL" if backend == "sqlite" else 'null value in column "robot_id"'
    with pytest.raises(StoreUnavailableError, match=message):
        store.add_observations([_obs(0), _obs(1), bad])
    assert store.count_observations() == 0
    assert store.add_observations([_obs(2)])  # the writer goes on after the rollback
    assert store.count_observations() == 1


def test_versions_activation_history(make_store: MakeStore) -> None:
    store = make_store()
    v1 = store.add_model(b"one", {"created": 1.0}, activate=True)
    v2 = store.add_model(b"two", {"created": 2.0}, activate=False)
    assert (v1, v2, store.active_version()) == (1, 2, 1)
    store.set_active(2)
    assert store.previous_active() == 1
    assert store.model_blob(2) == b"two"
    store.delete_model(1)
    assert store.previous_active() is None
    with pytest.raises(NotFoundError):
        store.set_active(1)
    with pytest.raises(NotFoundError):
        store.model_blob(1)
    store.close()


def test_snapshot_npz_round_trip_without_pickle(tmp_path: Path, make_store: MakeStore) -> None:
    settings = settings_for(tmp_path / "s.db")
    store = make_store()
    engine = Engine(store, settings)
    engine.start()
    try:
        engine.observe_many([wire.Observation(**o) for o in survey(15) + walk(150)])
        engine.train(wire.TrainRequest())
        snap = engine.snapshot
        assert snap is not None and snap.graph is not None
        blob = snap.to_npz_bytes()
        with zipfile.ZipFile(io.BytesIO(blob)) as z:
            for name in z.namelist():
                with z.open(name) as f:
                    arr = np.lib.format.read_array(f, allow_pickle=False)
                    assert arr.dtype != object, name
        back = Snapshot.from_npz_bytes(blob, version=snap.version)
        X = np.asarray([o["bearings"] for o in survey(2, seed=4)], dtype=np.float64)
        for metric in wire.MEASURES:
            assert np.array_equal(back.classifier.predict_proba(X, metric), snap.classifier.predict_proba(X, metric))
        a, b = X[0], X[-1]
        assert back.graph is not None
        assert back.graph.distance(a, b).distance == snap.graph.distance(a, b).distance
        assert snap.som is not None and back.som is not None
        assert back.parts == snap.parts == ["cells", "robot_cells", "geometric", "graph", "som"]
        for metric in wire.MEASURES:
            P, unknown = snap.som.neuron_proba(X, metric, 1e-3)
            P_back, unknown_back = back.som.neuron_proba(X, metric, 1e-3)
            assert np.array_equal(P_back, P) and np.array_equal(unknown_back, unknown)
        assert np.array_equal(back.som.som.prototypes_, snap.som.som.prototypes_)
        assert np.array_equal(back.som.cell_counts, snap.som.cell_counts)
        assert np.array_equal(back.som.centroids, snap.som.centroids, equal_nan=True)
        assert np.array_equal(back.som.som.neuron_of(X), snap.som.som.neuron_of(X))
        assert back.meta == snap.meta
        with pytest.raises(InvalidInputError):
            Snapshot.from_npz_bytes(b"not an archive", version=1)
    finally:
        engine.close()
        store.close()


def test_a_batch_is_stored_in_radians_as_each_observation_converts_itself(
    tmp_path: Path, make_store: MakeStore
) -> None:
    """observe_many converts a batch's bearings in one numpy pass; each stored row equals its own radians()
    bit for bit (degrees, radians out of [-pi, pi), unseen landmarks), and a wrong length is refused by name."""
    settings = settings_for(tmp_path / "s.db")
    store = make_store()
    engine = Engine(store, settings)
    engine.start()
    try:
        batch = [
            wire.Observation(robot_id="r", bearings=[10.0, -190.0, None, 359.5], unit="deg"),
            wire.Observation(robot_id="r", bearings=[3.5, -3.2, 0.1, None]),
            wire.Observation(robot_id="r", bearings=[0.1, 0.2, 0.3]),  # three of four: refused alone
            wire.Observation(robot_id="r", bearings=[-6.0, 6.2, 1e-300, -0.0], unit="rad"),
        ]
        answers = engine.observe_many(batch, on_invalid="skip")
        assert answers == [None] * 4  # no model yet
        stored = sorted(store.list_observations("r"), key=lambda o: o.id)
        assert len(stored) == 3
        for row, obs in zip(stored, [batch[0], batch[1], batch[3]], strict=True):
            expected = obs.radians()
            got = np.array(row.bearings, dtype=np.float64)
            assert got.tobytes() == expected.tobytes()
        with pytest.raises(InvalidInputError) as refused:
            engine.observe_many(batch)
        assert refused.value.field == "observations.2.bearings"
    finally:
        engine.close()
        store.close()
