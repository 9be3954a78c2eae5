"""Fixtures of the REST tests: a real uvicorn server on a free loopback port, with or without a trained model; and
the store tests' stores, on both backends (SQLite files, and schemas of a temporary PostgreSQL cluster)."""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from service.store import Store
from tests.api.servers import ThreadServer, settings_for, survey, walk
from tests.pg_cluster import Cluster, find_bindir

BACKENDS = ["sqlite", "postgresql"]


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[Cluster]:
    """One temporary PostgreSQL cluster for the session (initdb + pg_ctl on a free loopback port; see
    :mod:`tests.pg_cluster`), stopped and deleted at the end; skips when the server binaries are missing."""
    bindir = find_bindir()
    if bindir is None:
        pytest.skip("no PostgreSQL server under /usr/lib/postgresql/*/bin (Debian's postgresql package)")
    cluster = Cluster(bindir)
    try:
        cluster.start()
        yield cluster
    finally:
        cluster.destroy()


@pytest.fixture
def pg_url(pg_cluster: Cluster) -> str:
    """The URL of a fresh, empty database of the session's cluster (one per test)."""
    import psycopg

    name = f"t_{uuid.uuid4().hex[:16]}"
    with psycopg.connect(pg_cluster.url(), autocommit=True) as conn:
        conn.execute(f'CREATE DATABASE "{name}"')
    return pg_cluster.url(name)


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    """Each store test runs once per backend: ``"sqlite"`` and ``"postgresql"``."""
    return str(request.param)


@pytest.fixture
def make_store(backend: str, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Callable[..., Store]]:
    """``make_store(name="s", **options)``: a store of this test's backend (the file ``tmp_path/<name>.db``, or the
    schema ``<name>`` of a fresh database); the same name opens the same data again.  All are closed at the end."""
    made: list[Store] = []
    url = request.getfixturevalue("pg_url") if backend == "postgresql" else None

    def make(name: str = "s", **options: Any) -> Store:
        store = (
            Store(tmp_path / f"{name}.db", **options) if url is None else Store.postgresql(url, schema=name, **options)
        )
        made.append(store)
        return store

    yield make
    for store in made:
        store.close()


@pytest.fixture
def server(tmp_path: Path) -> Iterator[ThreadServer]:
    """A fresh service (empty store, no model) on a free port."""
    with ThreadServer(settings_for(tmp_path / "bearloc.db")) as srv:
        yield srv


@pytest.fixture
def client(server: ThreadServer) -> Iterator[httpx.Client]:
    """An httpx client bound to :func:`server`."""
    with httpx.Client(base_url=server.base_url, timeout=30.0) as c:
        yield c


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadServer]:
    """One service per test module with survey data and a random walk stored and a model (cells + graph) trained."""
    db = tmp_path_factory.mktemp("trained") / "bearloc.db"
    with ThreadServer(settings_for(db)) as srv, httpx.Client(base_url=srv.base_url, timeout=60.0) as c:
        assert c.post("/observations", json={"observations": survey(30)}).status_code == 202
        assert c.post("/observations", json={"observations": walk(300)}).status_code == 202
        r = c.post("/models/train", json={})
        assert r.status_code == 200, r.text
        yield srv


@pytest.fixture
def tclient(trained: ThreadServer) -> Iterator[httpx.Client]:
    """An httpx client bound to the module's trained server."""
    with httpx.Client(base_url=trained.base_url, timeout=30.0) as c:
        yield c
