"""The PostgreSQL store behind a real service (``store.url``), on the session's temporary cluster.

The store's own behaviour is tested on both backends in ``test_store.py`` and
``test_store_contract.py``; here: a uvicorn server on PostgreSQL keeps its data
and active model across a restart, a write while the database server is down
is a 503 naming the reason and writes resume once it is back (no restart of the
service), each site is its own schema, and a server that refuses writes (a
standby's SQLSTATE 25006) puts the store in read-only mode and back.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg
import pytest

from service.store import NewObservation, Store, StoreOpenError, StoreReadOnlyError
from service.store import postgres as store_postgres
from service.store import read_only as store_read_only
from service.store.postgres import site_schema
from tests.api.servers import ThreadServer, settings_for, survey
from tests.pg_cluster import Cluster
from tests.site_data import LAB_DOC, lab_survey

QUERY = {"bearings": [-1.86, -1.28, 1.28, 1.86]}


def _schemas(url: str) -> set[str]:
    with psycopg.connect(url, autocommit=True) as conn:
        return {r[0] for r in conn.execute("SELECT nspname FROM pg_namespace").fetchall()}


def _ok(r: httpx.Response, status: int = 200) -> httpx.Response:
    assert r.status_code == status, r.text
    return r


def test_a_service_on_postgresql_keeps_its_data_and_active_model_across_a_restart(pg_url: str, tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "unused.db", store={"url": pg_url})
    with ThreadServer(settings) as server, httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        assert _ok(c.post("/observations", json={"observations": survey(20)}), 202).json() == {"accepted": 300}
        version = _ok(c.post("/models/train", json={})).json()["version"]
        first = _ok(c.post("/localize", json=QUERY)).json()
        assert first["cell"] == 8 and first["model_version"] == version
    assert not (tmp_path / "unused.db").exists()  # nothing went to SQLite
    assert {"bearloc"} <= _schemas(pg_url)
    with ThreadServer(settings) as server, httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        models = _ok(c.get("/models")).json()
        assert models["active"] == version and [m["version"] for m in models["models"]] == [version]
        assert _ok(c.post("/localize", json=QUERY)).json() == first  # the same model answers the same
        assert len(_ok(c.get("/observations", params={"limit": 1000})).json()["observations"]) == 300
        _ok(c.get("/readyz"))


def test_a_write_while_the_database_server_is_down_is_503_with_its_reason_and_writes_resume(
    pg_cluster: Cluster, pg_url: str, tmp_path: Path
) -> None:
    settings = settings_for(tmp_path / "unused.db", store={"url": pg_url})
    with ThreadServer(settings) as server, httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        _ok(c.post("/observations", json={"observations": survey(1)}), 202)
        pg_cluster.stop()
        try:
            r = c.post("/observations", json={"observations": survey(1, seed=2)})
            assert r.status_code == 503 and r.headers["retry-after"] == "5", r.text
            [detail] = r.json()["detail"]
            assert detail["type"] == "store_unavailable"
            assert detail["msg"].startswith("store unavailable: connection failed: ")
            assert "Connection refused" in detail["msg"]
            ready = c.get("/readyz")
            assert ready.status_code == 503 and "Connection refused" in ready.json()["error"]
        finally:
            pg_cluster.start()
        _ok(c.post("/observations", json={"observations": survey(1, seed=3)}), 202)  # the same service, no restart
        _ok(c.get("/readyz"))
        assert len(_ok(c.get("/observations", params={"limit": 1000})).json()["observations"]) == 30


def test_each_site_is_its_own_schema_and_deleting_it_drops_the_schema(pg_url: str, tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "unused.db", store={"url": pg_url})
    with ThreadServer(settings) as server, httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        _ok(c.post("/sites", json=LAB_DOC), 201)
        _ok(c.post("/sites/lab/observations", json={"observations": lab_survey(2)}), 202)
        assert "site_lab" in _schemas(pg_url)
        with psycopg.connect(pg_url) as conn:
            n_lab = conn.execute("SELECT COUNT(*) FROM site_lab.observations").fetchone()
            n_main = conn.execute("SELECT COUNT(*) FROM bearloc.observations").fetchone()
            assert n_lab is not None and n_lab[0] > 0 and n_main == (0,)
            assert conn.execute("SELECT file FROM bearloc.sites WHERE id = 'lab'").fetchone() == ("site_lab",)
    with ThreadServer(settings) as server, httpx.Client(base_url=server.base_url, timeout=60.0) as c:
        assert _ok(c.get("/sites/lab")).json() == LAB_DOC  # registered in the main schema: back after a restart
        _ok(c.delete("/sites/lab", params={"purge": "true"}), 204)
        assert "site_lab" not in _schemas(pg_url)


def test_site_schema_names_fit_postgresql_identifiers() -> None:
    assert site_schema("lab-2.b") == "site_lab-2.b"
    long_a, long_b = "a" * 64, "a" * 63 + "b"
    assert len(site_schema(long_a)) <= 63 and site_schema(long_a) != site_schema(long_b)  # never truncated alike
    assert site_schema("a" * 58) == "site_" + "a" * 58  # exactly 63


def _obs() -> NewObservation:
    return NewObservation("r", 1.0, np.array([0.1, 0.2]), None, None, "test")


def test_a_server_that_refuses_writes_puts_the_store_in_read_only_mode_and_back(
    pg_url: str, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """A standby, or ``default_transaction_read_only``: SQLSTATE 25006 on a write is read-only mode (503
    ``store_read_only``), reads go on, and a probe write (at most every ``probe_every_s``) finds it writable again."""
    now = [1000.0]

    class Clock:
        @staticmethod
        def monotonic() -> float:
            return now[0]

        @staticmethod
        def time() -> float:
            return now[0]

    monkeypatch.setattr(store_postgres, "time", Clock)
    monkeypatch.setattr(store_read_only, "time", Clock)
    store = Store.postgresql(pg_url, schema="ro", probe_every_s=10.0)
    admin: Any = psycopg.connect(pg_url, autocommit=True)
    try:
        assert store.add_observations([_obs()]) == [1]
        dbname = pg_url.rsplit("/", 1)[1]
        admin.execute(f'ALTER DATABASE "{dbname}" SET default_transaction_read_only = on')
        # the store's sessions end (as at a failover); the new ones start read-only
        admin.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s AND pid <> pg_backend_pid()",
            (dbname,),
        )
        with caplog.at_level(logging.WARNING, logger="service.store"), pytest.raises(StoreReadOnlyError) as refused:
            store.add_observations([_obs()])
        reason = refused.value.reason
        assert reason == "cannot execute INSERT in a read-only transaction"
        assert store.read_only == reason
        assert [r.getMessage() for r in caplog.records] == [
            f"store {store.location} became read-only ({reason}): serving reads, refusing writes"
        ]
        assert store.count_observations() == 1  # reads are served
        with pytest.raises(StoreReadOnlyError):
            store.check_writable()
        admin.execute(f'ALTER DATABASE "{dbname}" SET default_transaction_read_only = off')
        admin.execute(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s AND pid <> pg_backend_pid()",
            (dbname,),
        )
        now[0] += 5.0
        with pytest.raises(StoreReadOnlyError):
            store.require_writable()  # no probe due yet
        now[0] += 5.0
        store.check_writable()  # the probe write commits: writable again
        assert store.read_only is None
        assert store.add_observations([_obs()])
        assert store.count_observations() == 2
    finally:
        admin.close()
        store.close()


def test_a_read_after_a_server_restart_succeeds_though_every_idle_connection_died(
    pg_cluster: Cluster, pg_url: str
) -> None:
    conns = store_postgres.PgConnections(
        pg_url, schema="restart", synchronous="NORMAL", busy_timeout_ms=1000, probe_every_s=1.0
    )
    try:
        idle = [conns._take() for _ in range(3)]  # three readers at once, then idle: all die with the server
        for conn in idle:
            conns._give(conn)
        pg_cluster.stop()
        pg_cluster.start()
        assert conns.fetchone("SELECT 1") == (1,)  # the retry opens a new connection, not the next dead one
    finally:
        conns.close()


def test_a_database_that_is_not_utf8_is_refused_at_open_naming_its_encoding(pg_cluster: Cluster) -> None:
    """initdb without a locale makes SQL_ASCII databases, whose text psycopg reads as bytes: every lease owner and
    site id would then compare unequal to its str.  The store refuses such a database with one clear line."""
    with psycopg.connect(pg_cluster.url(), autocommit=True) as conn:
        conn.execute("CREATE DATABASE t_sql_ascii ENCODING 'SQL_ASCII' LC_COLLATE 'C' LC_CTYPE 'C' TEMPLATE template0")
    with pytest.raises(StoreOpenError) as err:
        Store.postgresql(pg_cluster.url("t_sql_ascii"), schema="s")
    assert "encoding is SQL_ASCII" in str(err.value) and "UTF8" in str(err.value)
