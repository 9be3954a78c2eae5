"""The store's contract, query by query, on real databases and without a server (fast: mutmut runs it).

Every filter, bound, limit and ordering of the observation queries; chunked
iteration; robot summaries; model versions and activations; site records; the
writer's pragmas; and read-only mode.  Every test that takes the ``store``
fixture (or ``make_store``) runs on both backends: a SQLite file and a schema of
a temporary PostgreSQL cluster (``tests/api/conftest.py``).  The tests named
``test_sqlite_...`` and the read-only section are about the SQLite file only
(its read-only file mode, WAL and pragmas have no PostgreSQL counterpart to test
this way).  Root ignores permission bits, so read-only
conditions are made here by answering ``os.access(..., W_OK)`` with ``False``
for chosen paths (and ``os.statvfs`` with a read-only flag for a read-only file
system): that is exactly what the store looks at.  The real conditions (an
immutable file, a read-only tmpfs) are in ``tests/reliability/test_read_only_store.py``.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from service.core.errors import NotFoundError
from service.store import (
    ModelRecord,
    NewObservation,
    RobotSummary,
    SiteRecord,
    Store,
    StoreOpenError,
    StoreReadOnlyError,
    StoreUnavailableError,
    WriterPragmas,
    unwritable_reason,
)
from service.store import access as store_access
from service.store import connections as store_connections
from service.store import postgres as store_postgres
from service.store import read_only as store_read_only
from service.store import repository as store_repository
from service.store.schema import bearings_complete, encode_bearings

_REAL_ACCESS = os.access


def _new(
    robot: str = "r",
    cell: int | None = None,
    bearings: tuple[float, ...] = (0.1, 0.2, 0.3),
    position: tuple[float, float] | None = None,
    t: float | None = 1.0,
    source: str = "test",
) -> NewObservation:
    return NewObservation(robot, t, np.array(bearings, dtype=np.float64), position, cell, source)


@pytest.fixture
def store(make_store: Callable[..., Store]) -> Store:
    """An empty store of the test's backend (closed by ``make_store``)."""
    return make_store()


class _Clock:
    """A settable ``time`` module for the store's modules: ``monotonic`` and ``time`` return ``now``."""

    def __init__(self) -> None:
        self.now = 1000.0

    def monotonic(self) -> float:
        return self.now

    def time(self) -> float:
        return self.now


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> _Clock:
    c = _Clock()
    monkeypatch.setattr(store_connections, "time", c)
    monkeypatch.setattr(store_postgres, "time", c)
    monkeypatch.setattr(store_read_only, "time", c)
    monkeypatch.setattr(store_repository, "time", c)
    return c


class _Denied:
    """``os.access`` that says "not writable" for the paths in ``paths`` (and is the real one otherwise)."""

    def __init__(self) -> None:
        self.paths: set[Path] = set()

    def __call__(self, path: Any, mode: int, *args: Any, **kwargs: Any) -> bool:
        if mode & os.W_OK and Path(path) in self.paths:
            return False
        return _REAL_ACCESS(path, mode, *args, **kwargs)


@pytest.fixture
def denied(monkeypatch: pytest.MonkeyPatch) -> _Denied:
    d = _Denied()
    monkeypatch.setattr(os, "access", d)
    return d


def _not_writable(p: Path) -> str:
    return f"{p} is not writable (immutable file or no write permission)"


# -- observations: counts, ids, listing -------------------------------------------------------------


def test_ids_count_and_max_id(store: Store) -> None:
    assert store.max_observation_id() == 0
    assert store.count_observations() == 0
    assert store.add_observations([]) == []
    assert store.add_observations([_new(cell=1), _new(), _new(cell=2)]) == [1, 2, 3]
    assert store.add_observations([_new(), _new()]) == [4, 5]
    assert store.max_observation_id() == 5
    assert store.count_observations() == 5
    assert store.count_observations(labelled=True) == 2
    assert store.count_observations(labelled=False) == 3


def test_list_observations_newest_first_limited_and_by_robot(store: Store, clock: _Clock) -> None:
    clock.now = 50.0
    store.add_observations(
        [
            _new("a", cell=3, bearings=(0.5, np.nan, -1.0), position=(1.5, -2.5), t=7.0, source="rest"),
            _new("b", t=None, source="zenoh"),
            _new("a", t=9.0),
        ]
    )
    got = store.list_observations()
    assert [o.id for o in got] == [3, 2, 1]
    first = got[2]
    assert first.robot_id == "a" and first.t == 7.0 and first.received == 50.0
    assert first.bearings == [0.5, None, -1.0]
    assert first.position == (1.5, -2.5) and first.cell == 3 and first.source == "rest"
    assert got[1].position is None and got[1].cell is None and got[1].t is None and got[1].source == "zenoh"
    assert [o.id for o in store.list_observations(limit=2)] == [3, 2]
    assert [o.id for o in store.list_observations(limit=1)] == [3]
    assert [o.id for o in store.list_observations("a")] == [3, 1]
    assert [o.id for o in store.list_observations("a", limit=1)] == [3]
    assert [o.id for o in store.list_observations(robot_id="b")] == [2]
    assert store.list_observations("nobody") == []


# -- observation_arrays: filters, bounds, limits, columns --------------------------------------------


def _fill(store: Store) -> None:
    """Ids 1..8: 1 labelled complete, 2 unlabelled incomplete, 3 other world, 4 labelled incomplete,
    5 unlabelled complete, 6 labelled complete, 7 unlabelled complete, 8 labelled complete."""
    store.add_observations(
        [
            _new("a", cell=1, bearings=(0.1, 0.2, 0.3), position=(1.0, 2.0), t=10.0),
            _new("b", bearings=(0.4, np.nan, 0.6), t=None),
            _new("a", cell=2, bearings=(0.1, 0.2)),
            _new("c", cell=4, bearings=(np.nan, 0.8, 0.9), position=(3.0, 4.0)),
            _new("a", bearings=(1.0, 1.1, 1.2), t=11.0),
            _new("b", cell=6, bearings=(1.3, 1.4, 1.5), position=(5.0, 6.0), t=12.0),
            _new("a", bearings=(1.6, 1.7, 1.8), t=13.0),
            _new("c", cell=8, bearings=(1.9, 2.0, 2.1), position=(7.0, 8.0), t=14.0),
        ]
    )


def _ids(a: Any) -> list[int]:
    return [int(i) for i in a.ids]


def test_observation_arrays_columns(store: Store) -> None:
    _fill(store)
    a = store.observation_arrays(3)
    assert _ids(a) == [1, 2, 4, 5, 6, 7, 8] and len(a) == 7
    assert a.ids.dtype == np.int64 and a.X.dtype == np.float64 and a.cells.dtype == np.int64
    assert a.X.shape == (7, 3) and a.positions.shape == (7, 2) and a.t.shape == (7,)
    np.testing.assert_array_equal(a.X[0], [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(a.X[1], [0.4, np.nan, 0.6])
    np.testing.assert_array_equal(a.X[6], [1.9, 2.0, 2.1])
    assert a.cells.tolist() == [1, 0, 4, 0, 6, 0, 8]
    np.testing.assert_array_equal(a.positions[0], [1.0, 2.0])
    np.testing.assert_array_equal(a.positions[1], [np.nan, np.nan])
    np.testing.assert_array_equal(a.positions[2], [3.0, 4.0])
    assert a.robot_ids == ["a", "b", "c", "a", "b", "a", "c"]
    np.testing.assert_array_equal(a.t, [10.0, np.nan, 1.0, 11.0, 12.0, 13.0, 14.0])
    two = store.observation_arrays(2)
    assert _ids(two) == [3] and two.X.shape == (1, 2)
    empty = store.observation_arrays(5)
    assert len(empty) == 0 and empty.X.shape == (0, 5) and empty.positions.shape == (0, 2) and empty.t.shape == (0,)
    assert empty.robot_ids == [] and empty.cells.shape == (0,)


def test_observation_arrays_filters_and_bounds(store: Store) -> None:
    _fill(store)
    assert _ids(store.observation_arrays(3, after_id=2)) == [4, 5, 6, 7, 8]
    assert _ids(store.observation_arrays(3, after_id=1)) == [2, 4, 5, 6, 7, 8]
    assert _ids(store.observation_arrays(3, upto_id=5)) == [1, 2, 4, 5]
    assert _ids(store.observation_arrays(3, upto_id=4)) == [1, 2, 4]
    assert _ids(store.observation_arrays(3, after_id=4, upto_id=6)) == [5, 6]
    assert _ids(store.observation_arrays(3, upto_id=0)) == []
    assert _ids(store.observation_arrays(3, labelled=True)) == [1, 4, 6, 8]
    assert _ids(store.observation_arrays(3, labelled=False)) == [2, 5, 7]
    assert _ids(store.observation_arrays(3, complete=True)) == [1, 5, 6, 7, 8]
    assert _ids(store.observation_arrays(3, complete=True, labelled=True)) == [1, 6, 8]
    assert _ids(store.observation_arrays(3, complete=True, labelled=False, after_id=5)) == [7]


def test_observation_arrays_newest_and_oldest(store: Store) -> None:
    _fill(store)
    assert _ids(store.observation_arrays(3, newest=3)) == [6, 7, 8]  # the newest three, oldest first
    assert _ids(store.observation_arrays(3, newest=1)) == [8]
    assert _ids(store.observation_arrays(3, newest=2, labelled=True)) == [6, 8]
    assert _ids(store.observation_arrays(3, newest=2, complete=True, upto_id=6)) == [5, 6]
    assert _ids(store.observation_arrays(3, newest=100)) == [1, 2, 4, 5, 6, 7, 8]
    assert _ids(store.observation_arrays(3, oldest=3)) == [1, 2, 4]
    assert _ids(store.observation_arrays(3, oldest=1, after_id=4)) == [5]
    assert _ids(store.observation_arrays(3, oldest=2, labelled=False)) == [2, 5]
    with pytest.raises(ValueError, match=r"^give newest or oldest, not both$"):
        store.observation_arrays(3, newest=1, oldest=1)


def test_iter_observation_arrays_chunks(store: Store) -> None:
    _fill(store)

    def chunks(**kw: Any) -> list[list[int]]:
        return [_ids(c) for c in store.iter_observation_arrays(3, **kw)]

    assert chunks(chunk_rows=3) == [[1, 2, 4], [5, 6, 7], [8]]
    assert chunks(chunk_rows=7) == [[1, 2, 4, 5, 6, 7, 8]]
    assert chunks(chunk_rows=1) == [[1], [2], [4], [5], [6], [7], [8]]
    assert chunks(chunk_rows=2, after_id=4) == [[5, 6], [7, 8]]
    assert chunks(chunk_rows=2, upto_id=5) == [[1, 2], [4, 5]]
    assert chunks(chunk_rows=2, after_id=1, upto_id=6) == [[2, 4], [5, 6]]
    assert chunks(chunk_rows=2, labelled=True) == [[1, 4], [6, 8]]
    assert chunks(chunk_rows=5, labelled=False) == [[2, 5, 7]]
    assert chunks(chunk_rows=2, after_id=8) == []
    assert [_ids(c) for c in store.iter_observation_arrays(2, chunk_rows=4)] == [[3]]
    assert [_ids(c) for c in store.iter_observation_arrays(4, chunk_rows=4)] == []  # no empty chunk
    for bad in (0, -1):
        with pytest.raises(ValueError, match=rf"^chunk_rows must be at least 1, got {bad}$"):
            next(store.iter_observation_arrays(3, chunk_rows=bad))


def test_iter_observation_arrays_does_not_chase_rows_stored_meanwhile(store: Store) -> None:
    _fill(store)
    it = store.iter_observation_arrays(3, chunk_rows=4)
    assert _ids(next(it)) == [1, 2, 4, 5]
    store.add_observations([_new(), _new()])  # ids 9 and 10, after iteration started
    assert [_ids(c) for c in it] == [[6, 7, 8]]


def test_robot_summaries(store: Store, clock: _Clock) -> None:
    assert store.robot_summaries() == []
    clock.now = 10.0
    store.add_observations([_new("b"), _new("a")])
    clock.now = 30.0
    store.add_observations([_new("b")])
    clock.now = 20.0
    store.add_observations([_new("c"), _new("b")])
    assert store.robot_summaries() == [
        RobotSummary(robot_id="a", last_seen=10.0, n_observations=1),
        RobotSummary(robot_id="b", last_seen=30.0, n_observations=3),
        RobotSummary(robot_id="c", last_seen=20.0, n_observations=1),
    ]


# -- model versions and activations -----------------------------------------------------------------


def _not_found(exc: pytest.ExceptionInfo[NotFoundError], message: str, field: str) -> None:
    assert str(exc.value) == f"{field}: {message}"
    assert exc.value.field == field


def test_model_versions(store: Store, clock: _Clock) -> None:
    assert store.list_models() == [] and store.active_version() is None and store.previous_active() is None
    clock.now = 77.0
    assert store.add_model(b"one", {"created": 5.5, "k": [1, 2]}, activate=False) == 1
    assert store.active_version() is None
    assert store.add_model(b"two", {"name": "x"}, activate=True) == 2
    assert store.active_version() == 2
    assert store.model(1) == ModelRecord(version=1, created=5.5, meta={"created": 5.5, "k": [1, 2]})
    assert store.model(2) == ModelRecord(version=2, created=77.0, meta={"name": "x"})
    assert store.list_models() == [store.model(1), store.model(2)]
    assert store.model_blob(1) == b"one" and store.model_blob(2) == b"two"
    assert isinstance(store.model_blob(1), bytes)
    for call in (store.model, store.model_blob, store.delete_model, store.set_active):
        with pytest.raises(NotFoundError) as exc:
            call(9)
        _not_found(exc, "no model version 9", "version")
    assert store.active_version() == 2  # a refused activation changes nothing
    store.delete_model(1)
    assert [m.version for m in store.list_models()] == [2]
    with pytest.raises(NotFoundError):
        store.model(1)
    assert store.add_model(b"three", {}, activate=False) == 3  # numbers are never reused


def test_activation_history_and_previous_active(store: Store) -> None:
    for i in range(1, 4):
        store.add_model(b"m%d" % i, {"created": float(i)}, activate=False)
    assert store.previous_active() is None
    store.set_active(1)
    assert store.active_version() == 1 and store.previous_active() is None
    store.set_active(2)
    assert store.active_version() == 2 and store.previous_active() == 1
    store.set_active(3)
    assert store.previous_active() == 2
    store.set_active(2)  # back to 2: the previous one is 3, the most recent other
    assert store.active_version() == 2 and store.previous_active() == 3
    store.delete_model(3)
    assert store.previous_active() == 1  # 3 is gone: the next most recent that still exists
    store.delete_model(1)
    assert store.previous_active() is None


# -- sites ------------------------------------------------------------------------------------------


def test_site_records(store: Store, clock: _Clock) -> None:
    assert store.list_sites() == []
    clock.now = 5.0
    store.add_site("zeta", {"name": "Z", "cells": [1, 2]}, "zeta.db")
    store.add_site("alpha", {"name": "A"}, "")  # same time: by id
    clock.now = 4.0
    store.add_site("mid", {}, "m.db")  # earlier time: first
    assert store.list_sites() == [
        SiteRecord(site_id="mid", document={}, file="m.db"),
        SiteRecord(site_id="alpha", document={"name": "A"}, file=""),
        SiteRecord(site_id="zeta", document={"name": "Z", "cells": [1, 2]}, file="zeta.db"),
    ]
    with pytest.raises(StoreUnavailableError):
        store.add_site("mid", {}, "again.db")  # ids are unique
    store.delete_site("alpha")
    assert [s.site_id for s in store.list_sites()] == ["mid", "zeta"]
    with pytest.raises(NotFoundError) as exc:
        store.delete_site("alpha")
    _not_found(exc, "unknown site 'alpha'", "site")


# -- the writer's pragmas and closing ------------------------------------------------------------------


@pytest.mark.parametrize("synchronous", ["FULL", "NORMAL"])
def test_writer_pragmas_and_reader_pragma(make_store: Callable[..., Store], backend: str, synchronous: str) -> None:
    store = make_store("p", synchronous=synchronous, busy_timeout_ms=1234)
    if backend == "sqlite":
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous=synchronous)
        assert store.pragma("busy_timeout") == 1234
        assert store.pragma("journal_mode") == "wal"
    else:  # PostgreSQL: its WAL always, synchronous_commit for synchronous, lock_timeout for busy_timeout_ms
        commit = {"FULL": "on", "NORMAL": "off"}[synchronous]
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous=commit)
        assert store.pragma("lock_timeout") == "1234ms"
        assert store.pragma("search_path") == "p"
    assert store.pragma("no_such_pragma") is None  # an unknown name answers nothing, on both
    with pytest.raises(ValueError, match=r"^bad pragma name 'x; DROP TABLE models'$"):
        store.pragma("x; DROP TABLE models")
    store.close()
    store.close()  # twice is fine
    with pytest.raises(RuntimeError, match=r"^store is closed$"):
        store.pragmas()
    with pytest.raises(RuntimeError, match=r"^store is closed$"):
        store.count_observations()
    with pytest.raises(RuntimeError, match=r"^store is closed$"):
        store.add_observations([_new()])


def test_bad_synchronous_on_both_backends(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^synchronous must be FULL or NORMAL, got 'OFF'$"):
        Store(tmp_path / "x.db", synchronous="OFF")
    with pytest.raises(ValueError, match=r"^synchronous must be FULL or NORMAL, got 'OFF'$"):
        Store.postgresql("postgresql://127.0.0.1:1/none", schema="s", synchronous="OFF")  # refused before connecting


def test_sqlite_unopenable_files(tmp_path: Path) -> None:
    bad = tmp_path / "junk.db"
    bad.write_bytes(b"this is not a database, just some bytes " * 100)
    with pytest.raises(StoreOpenError) as exc:
        Store(bad)
    assert str(exc.value) == f"cannot open the store {bad}: file is not a database"
    assert exc.value.path == bad and exc.value.reason == "file is not a database"


# -- read-only mode (SQLite only: an unwritable file; PostgreSQL's is in test_store_postgresql.py) -----


def test_unwritable_reason(tmp_path: Path, denied: _Denied, monkeypatch: pytest.MonkeyPatch) -> None:
    db = tmp_path / "u.db"
    assert unwritable_reason(db) is None  # missing, folder writable
    denied.paths.add(tmp_path)
    assert unwritable_reason(db) == _not_writable(tmp_path)  # missing, folder not writable
    db.write_bytes(b"")
    assert unwritable_reason(db) == _not_writable(tmp_path)  # no -wal / -shm and the folder cannot make them
    wal, shm = tmp_path / "u.db-wal", tmp_path / "u.db-shm"
    wal.write_bytes(b"")
    assert unwritable_reason(db) == _not_writable(tmp_path)  # the -shm is still missing
    shm.write_bytes(b"")
    assert unwritable_reason(db) is None  # both there and writable: the folder does not matter
    denied.paths.add(shm)
    assert unwritable_reason(db) == _not_writable(shm)
    denied.paths.discard(shm)
    denied.paths.add(wal)
    assert unwritable_reason(db) == _not_writable(wal)
    denied.paths.add(db)
    assert unwritable_reason(db) == _not_writable(db)
    denied.paths.clear()
    shm.unlink()
    assert unwritable_reason(db) is None  # a missing -shm the folder can create
    # a read-only file system is named as such
    monkeypatch.setattr(store_access.os, "statvfs", lambda p: SimpleNamespace(f_flag=os.ST_RDONLY))
    denied.paths.add(db)
    assert unwritable_reason(db) == f"{tmp_path} is on a read-only file system"
    assert store_access.describe_unwritable(tmp_path) == f"{tmp_path} is on a read-only file system"
    monkeypatch.setattr(store_access.os, "statvfs", lambda p: SimpleNamespace(f_flag=0))
    assert store_access.describe_unwritable(tmp_path) == _not_writable(tmp_path)


def _written(tmp_path: Path) -> Path:
    db = tmp_path / "ro.db"
    s = Store(db)
    s.add_observations([_new(cell=1), _new()])
    s.add_model(b"blob", {"created": 1.0}, activate=True)
    s.close()
    return db


def _files(db: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(db.parent.iterdir()) if p.name.startswith(db.name)}


def test_opened_read_only_serves_reads_refuses_writes_and_recovers(
    tmp_path: Path, denied: _Denied, clock: _Clock, caplog: pytest.LogCaptureFixture
) -> None:
    db = _written(tmp_path)
    denied.paths.add(db)
    reason = _not_writable(db)
    with caplog.at_level(logging.WARNING, logger="service.store"):
        store = Store(db, probe_every_s=10.0)
    try:
        assert store.read_only == reason
        assert [r.getMessage() for r in caplog.records] == [
            f"store {db} is read-only ({reason}): opened with mode=ro; serving reads, refusing writes,"
            " looking again every 10 s"
        ]
        caplog.clear()
        before = _files(db)
        assert store.count_observations() == 2 and store.count_observations(labelled=True) == 1
        assert store.model_blob(1) == b"blob" and store.active_version() == 1
        assert store.pragma("query_only") == 1
        seen: list[int] = []
        for _ in range(2):  # read-only connections of ended threads are closed from this one
            worker = threading.Thread(target=lambda: seen.append(store.count_observations()))
            worker.start()
            worker.join()
        assert store.count_observations() == 2 and seen == [2, 2]
        writes = [
            lambda: store.add_observations([_new()]),
            lambda: store.add_model(b"x", {}, activate=True),
            lambda: store.set_active(1),
            lambda: store.delete_model(1),
            lambda: store.add_site("s", {}, ""),
            lambda: store.delete_site("s"),
            store.require_writable,
            store.check_writable,
            store.pragmas,
        ]
        for write in writes:
            with pytest.raises(StoreReadOnlyError) as exc:
                write()
            assert exc.value.path == db and exc.value.reason == reason and exc.value.status == 503
            assert str(exc.value) == f"store {db} is read-only ({reason}): reads are served, writes are refused"
        assert store.add_observations([]) == []  # nothing to write: nothing refused
        assert _files(db) == before  # byte-identical
        denied.paths.clear()  # writable again, but no probe is due yet
        clock.now += 9.9
        with pytest.raises(StoreReadOnlyError):
            store.add_observations([_new()])
        with pytest.raises(StoreReadOnlyError):
            store.require_writable()
        assert store.read_only == reason
        clock.now += 0.1  # exactly probe_every_s after the open
        with caplog.at_level(logging.WARNING, logger="service.store"):
            store.require_writable()
        assert store.read_only is None
        assert [r.getMessage() for r in caplog.records] == [
            f"store {db} is writable again (was: {reason}): writes resume"
        ]
        assert store.pragma("query_only") == 0  # this thread's reader was reopened as a normal one
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous="FULL")
        assert store.add_observations([_new()]) == [3]
        store.check_writable()
        assert len(store._db._readers) == 1  # the old read connection was dropped from the list

        def read() -> None:
            after.append((store.count_observations(), store.pragma("query_only")))

        after: list[tuple[int, int]] = []
        worker = threading.Thread(target=read)  # a thread's first read after the switch
        worker.start()
        worker.join()
        assert after == [(3, 0)]
    finally:
        store.close()


def test_a_store_that_turns_read_only_and_back_while_running(
    tmp_path: Path, denied: _Denied, clock: _Clock, caplog: pytest.LogCaptureFixture
) -> None:
    db = tmp_path / "live.db"
    store = Store(db, probe_every_s=10.0)
    try:
        store.add_observations([_new()])
        denied.paths.add(db)
        clock.now += 9.0
        store.check_writable()  # no look due yet: still writable
        assert store.read_only is None
        clock.now += 1.0
        with caplog.at_level(logging.WARNING, logger="service.store"):
            with pytest.raises(StoreReadOnlyError):
                store.check_writable()
            clock.now += 10.0
            with pytest.raises(StoreReadOnlyError):
                store.check_writable()  # still unwritable: no second warning
        assert [r.getMessage() for r in caplog.records] == [
            f"store {db} became read-only ({_not_writable(db)}): serving reads, refusing writes"
        ]
        assert store.read_only == _not_writable(db)
        assert store.count_observations() == 1
        denied.paths.clear()
        clock.now += 5.0  # the switch restarted the clock: no probe due
        with pytest.raises(StoreReadOnlyError):
            store.add_observations([_new()])
        clock.now += 5.0
        assert store.add_observations([_new()]) == [2]  # the write attempt probed, found it writable
        assert store.read_only is None
        store.check_writable()
        assert store.count_observations() == 2
    finally:
        store.close()


def test_still_unwritable_at_the_probe_keeps_the_new_reason(tmp_path: Path, denied: _Denied, clock: _Clock) -> None:
    db = _written(tmp_path)
    denied.paths.add(db)
    store = Store(db, probe_every_s=1.0)
    try:
        denied.paths.clear()
        denied.paths.add(tmp_path)  # the file is writable now, the folder not, and the -shm is missing
        (tmp_path / "ro.db-shm").unlink(missing_ok=True)
        clock.now += 1.0
        with pytest.raises(StoreReadOnlyError) as exc:
            store.require_writable()
        assert exc.value.reason == _not_writable(tmp_path)
        assert store.read_only == _not_writable(tmp_path)
    finally:
        store.close()


def test_a_missing_file_in_an_unwritable_folder_refuses_to_start(tmp_path: Path, denied: _Denied) -> None:
    db = tmp_path / "none.db"
    denied.paths.add(tmp_path)
    with pytest.raises(StoreOpenError) as exc:
        Store(db)
    reason = _not_writable(tmp_path)
    assert exc.value.path == db
    assert exc.value.reason == f"no such file, and it cannot be created: {reason}"
    assert str(exc.value) == (
        f"cannot open the store {db}: no such file, and it cannot be created: {reason}"
        f" ({tmp_path} is not writable: read-only file or file system?)"
    )
    assert not db.exists()


def test_an_unwritable_file_that_is_not_a_store_cannot_be_read_either(tmp_path: Path, denied: _Denied) -> None:
    db = tmp_path / "junk.db"
    db.write_bytes(b"not sqlite " * 200)
    denied.paths.add(db)
    with pytest.raises(StoreOpenError) as exc:
        Store(db)
    message = str(exc.value)
    assert message.startswith(
        f"cannot open the store {db}: read-only ({_not_writable(db)}) and cannot be read either: "
    )
    assert "mode=ro: file is not a database" in message
    assert "immutable=1: file is not a database" in message
    assert message.endswith(f" ({db} is not writable: read-only file or file system?)")


def test_an_unwritable_file_with_committed_rows_in_its_wal_is_not_opened_immutable(
    tmp_path: Path, denied: _Denied
) -> None:
    db = tmp_path / "w.db"
    db.write_bytes(b"not sqlite " * 200)
    (tmp_path / "w.db-wal").write_bytes(b"x")  # one byte is already content
    denied.paths.add(db)
    with pytest.raises(StoreOpenError) as exc:
        Store(db)
    assert str(exc.value).endswith(
        "mode=ro: file is not a database; immutable=1: not used, the -wal file holds committed rows the main file"
        f" lacks ({db} is not writable: read-only file or file system?)"
    )


def test_an_unwritable_sqlite_file_that_is_not_a_bearloc_store_is_refused(tmp_path: Path, denied: _Denied) -> None:
    db = tmp_path / "other.db"
    conn = sqlite3.connect(db)
    conn.execute("CREATE TABLE t (x)")
    conn.commit()
    conn.close()
    denied.paths.add(db)
    with pytest.raises(StoreOpenError) as exc:
        Store(db)
    assert "mode=ro: no such table: state; immutable=1: no such table: state" in str(exc.value)


def test_read_connections_of_ended_threads_are_closed(store: Store, backend: str) -> None:
    store.add_observations([_new()])
    counts: list[int] = []
    for _ in range(3):
        worker = threading.Thread(target=lambda: counts.append(store.count_observations()))
        worker.start()
        worker.join()
    assert counts == [1, 1, 1]
    assert store.count_observations() == 1
    assert store.count_observations() == 1  # the same connection again
    if backend == "sqlite":
        assert len(store._db._readers) == 1  # type: ignore[attr-defined]  # this thread's: each ended one's closed
    else:
        assert len(store._db._idle) == 1  # type: ignore[attr-defined]  # one pooled reader served them all


def test_list_observations_default_limit_is_100(store: Store) -> None:
    store.add_observations([_new() for _ in range(101)])
    got = store.list_observations()
    assert len(got) == 100 and got[0].id == 101 and got[-1].id == 2


def test_bearings_complete_refuses_what_is_not_a_blob_of_float64() -> None:
    assert bearings_complete(None) == 0
    assert bearings_complete(b"\x00" * 7) == 0
    assert bearings_complete(b"\x00" * 9) == 0
    assert bearings_complete(encode_bearings(np.array([0.1, 0.2]))) == 1
    assert bearings_complete(encode_bearings(np.array([0.1, np.nan]))) == 0
    assert bearings_complete(b"") == 1  # no bearing is unseen


def test_sqlite_pragma_failures_and_odd_values(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = Store(tmp_path / "s.db")
    assert store.pragma("no_such_pragma") is None  # SQLite answers an unknown pragma with no row

    class FakeWriter:
        def __init__(self, level: int | None) -> None:
            self.level = level

        def execute(self, sql: str) -> Any:
            if self.level is None:
                raise sqlite3.OperationalError("boom")
            return SimpleNamespace(fetchone=lambda: ("wal",) if "journal" in sql else (self.level,))

        def close(self) -> None:
            pass

    real = store._db._writer
    try:
        monkeypatch.setattr(store._db, "_writer", FakeWriter(7))
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous="7")
        monkeypatch.setattr(store._db, "_writer", FakeWriter(1))
        assert store.pragmas() == WriterPragmas(journal_mode="wal", synchronous="NORMAL")
        monkeypatch.setattr(store._db, "_writer", FakeWriter(None))
        with pytest.raises(StoreUnavailableError) as exc:
            store.pragmas()
        assert exc.value.reason == "boom"
    finally:
        monkeypatch.setattr(store._db, "_writer", real)
        store.close()


def test_an_empty_sqlite_message_is_replaced_by_the_error_class() -> None:
    assert StoreUnavailableError.from_sqlite(sqlite3.OperationalError()).reason == "OperationalError"
    assert StoreUnavailableError.from_sqlite(sqlite3.DatabaseError("x y")).reason == "x y"


def test_describe_unwritable_when_statvfs_fails(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fail(p: Any) -> Any:
        raise OSError("no statvfs here")

    monkeypatch.setattr(store_access.os, "statvfs", fail)
    assert store_access.describe_unwritable(tmp_path / "f.db") == _not_writable(tmp_path / "f.db")


def test_a_failing_read_is_a_store_unavailable_error_with_the_database_reason(
    make_store: Callable[..., Store], backend: str
) -> None:
    store = make_store("d")
    if backend == "sqlite":
        assert store.path is not None
        other = sqlite3.connect(store.path)
        other.execute("DROP TABLE sites")
        other.execute("DROP TABLE observations")
        other.commit()
        other.close()
        missing = "no such table: {}"
    else:
        import psycopg

        with psycopg.connect(store._db._conninfo, autocommit=True) as pg:  # type: ignore[attr-defined]
            pg.execute("DROP TABLE d.sites")
            pg.execute("DROP TABLE d.observations")
        missing = 'relation "{}" does not exist'
    with pytest.raises(StoreUnavailableError) as many:
        store.list_sites()  # fetchall
    assert many.value.reason == missing.format("sites")
    with pytest.raises(StoreUnavailableError) as one:
        store.count_observations()  # fetchone
    assert one.value.reason == missing.format("observations")


def test_a_failed_probe_stays_read_only_and_says_why(
    tmp_path: Path, denied: _Denied, clock: _Clock, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = tmp_path / "probe.db"
    store = Store(db, busy_timeout_ms=50, probe_every_s=1.0)
    other = sqlite3.connect(db, isolation_level=None)
    try:
        denied.paths.add(db)
        clock.now += 1.0
        with pytest.raises(StoreReadOnlyError):
            store.check_writable()
        denied.paths.clear()
        other.execute("BEGIN IMMEDIATE")  # the probe write cannot get the lock
        clock.now += 1.0
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="service.store"), pytest.raises(StoreReadOnlyError):
            store.require_writable()
        assert [r.getMessage() for r in caplog.records] == [f"store {db} still read-only: database is locked"]
        other.execute("ROLLBACK")
        clock.now += 1.0
        assert store.add_observations([_new()]) == [1]  # the same writer probes again and goes on
    finally:
        other.close()
        store.close()


def test_a_writer_that_cannot_be_opened_at_the_probe_stays_read_only(
    tmp_path: Path, denied: _Denied, clock: _Clock, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = _written(tmp_path)
    denied.paths.add(db)
    store = Store(db, probe_every_s=1.0)
    try:
        denied.paths.clear()

        def refuse() -> sqlite3.Connection:
            raise sqlite3.OperationalError("nope")

        monkeypatch.setattr(store._db, "_open_writer", refuse)
        clock.now += 1.0
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="service.store"), pytest.raises(StoreReadOnlyError):
            store.require_writable()
        assert [r.getMessage() for r in caplog.records] == [f"store {db} still read-only: nope"]
        assert store.read_only == _not_writable(db)
    finally:
        store.close()


def test_an_empty_wal_does_not_stop_the_immutable_try(tmp_path: Path, denied: _Denied) -> None:
    db = tmp_path / "e.db"
    db.write_bytes(b"not sqlite " * 200)
    (tmp_path / "e.db-wal").write_bytes(b"")
    denied.paths.add(db)
    with pytest.raises(StoreOpenError) as exc:
        Store(db)
    assert "mode=ro: file is not a database; immutable=1: file is not a database" in str(exc.value)


def test_folders_defaults_and_a_folder_that_cannot_be_made(tmp_path: Path, clock: _Clock, denied: _Denied) -> None:
    store = Store(tmp_path / "a" / "b" / "c" / "s.db")
    try:
        assert store.pragma("busy_timeout") == 5000
        store.check_writable()
        with sqlite3.connect(store.path) as conn:  # a healthy store's readiness check writes nothing
            assert conn.execute("SELECT COUNT(*) FROM state WHERE key = 'write_probe'").fetchone() == (0,)
        denied.paths.add(store.path)
        clock.now += 1.0  # the default probe_every_s
        with pytest.raises(StoreReadOnlyError):
            store.check_writable()
    finally:
        store.close()
    (tmp_path / "file").write_text("x")
    bad = tmp_path / "file" / "sub" / "s.db"
    with pytest.raises(StoreOpenError) as exc:
        Store(bad)
    assert exc.value.path == bad
    assert exc.value.reason == "cannot create its folder: Not a directory"
    assert str(exc.value).startswith(f"cannot open the store {bad}: cannot create its folder: Not a directory")


def test_a_writer_that_fails_to_open_on_an_unwritable_file_opens_read_only(
    tmp_path: Path, denied: _Denied, monkeypatch: pytest.MonkeyPatch
) -> None:
    db = _written(tmp_path)

    def turns_unwritable(self: Any) -> sqlite3.Connection:
        denied.paths.add(db)  # the file became unwritable between the look and the open
        raise sqlite3.OperationalError("attempt to write a readonly database")

    monkeypatch.setattr(store_connections.Connections, "_open_writer", turns_unwritable)
    store = Store(db)
    try:
        assert store.read_only == _not_writable(db)
        assert store.count_observations() == 2
    finally:
        store.close()


def test_a_probe_that_fails_inside_its_transaction_rolls_back(
    tmp_path: Path, denied: _Denied, clock: _Clock, caplog: pytest.LogCaptureFixture
) -> None:
    db = tmp_path / "rb.db"
    store = Store(db, probe_every_s=1.0)
    try:
        denied.paths.add(db)
        clock.now += 1.0
        with pytest.raises(StoreReadOnlyError):
            store.check_writable()
        denied.paths.clear()
        with sqlite3.connect(db) as other:
            other.execute("ALTER TABLE state RENAME TO state_away")
        clock.now += 1.0
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="service.store"), pytest.raises(StoreReadOnlyError):
            store.require_writable()
        assert [r.getMessage() for r in caplog.records] == [f"store {db} still read-only: no such table: state"]
        with sqlite3.connect(db) as other:
            other.execute("ALTER TABLE state_away RENAME TO state")
        clock.now += 1.0
        store.require_writable()  # the failed probe left no transaction open
        assert store.add_observations([_new()]) == [1]
    finally:
        store.close()


def test_a_thread_keeps_its_read_connection_also_after_the_switch(
    tmp_path: Path, denied: _Denied, clock: _Clock
) -> None:
    db = _written(tmp_path)
    denied.paths.add(db)
    store = Store(db, probe_every_s=1.0)
    try:
        first = store._db._reader()
        assert store._db._reader() is first  # kept between reads
        denied.paths.clear()
        clock.now += 1.0
        store.require_writable()
        second = store._db._reader()
        assert second is not first  # reopened once, as a normal connection
        assert store._db._reader() is second and store._db._reader() is second
    finally:
        store.close()
