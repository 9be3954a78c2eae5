"""Fixtures of the replica tests: one PostgreSQL cluster for the session (tests/api/conftest.py's), a zenoh router
(a router-mode session), and ``bearloc serve`` replicas in subprocesses, zenoh clients of that router.

Waits poll with deadlines; the failover time is measured, not slept for.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import psycopg
import pytest
import zenoh

from client.local import free_port, stop_process
from tests.api.conftest import pg_cluster, pg_url  # noqa: F401  (the session's PostgreSQL cluster)
from tests.api.servers import ProcessServer
from tests.site_data import site_doc
from tests.zenoh.conftest import router_session, session_config

SITES = ["paper", "lab", "hall"]
#: the other sites' documents (paper ships with the package)
DOCS = [site_doc("lab"), site_doc("hall", width=6.0, height=4.0, rows=4, cols=6)]


class Replica(ProcessServer):
    """A ``bearloc serve`` replica over the test's database, a zenoh client of the router."""

    def __init__(self, tmp: Path, replica_id: str, url: str, router: int, **cluster: float) -> None:
        env = {
            "BEARLOC_STORE__URL": url,
            "BEARLOC_STORE__SYNCHRONOUS": "NORMAL",
            "BEARLOC_CLUSTER__REPLICA_ID": replica_id,
            "BEARLOC_ZENOH__ENABLED": "true",
            "BEARLOC_ZENOH__MODE": "client",
            "BEARLOC_ZENOH__CONNECT": json.dumps([f"tcp/127.0.0.1:{router}"]),
            "BEARLOC_ZENOH__LISTEN": "[]",
            "BEARLOC_SITES": json.dumps(DOCS),
            "BEARLOC_GRAPH__ENABLED": "false",
            "BEARLOC_LOG_LEVEL": "info",
            **{f"BEARLOC_CLUSTER__{k.upper()}": str(v) for k, v in cluster.items()},
        }
        super().__init__(tmp / f"{replica_id}.unused.db", env=env)
        self.replica_id = replica_id

    def launch(self) -> Replica:
        """Start the process without waiting (see :meth:`ready`)."""
        import subprocess
        import sys

        from tests.api.servers import REPO

        cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(self.port)]
        self.proc = subprocess.Popen(cmd, env=self.env, cwd=REPO)
        return self

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=60)


def owners(url: str) -> dict[str, str]:
    """The lease table: site -> owner (unexpired leases only)."""
    with psycopg.connect(url, autocommit=True) as conn:
        rows = conn.execute("SELECT site, owner FROM bearloc.site_leases WHERE expires_at > now()").fetchall()
    return {str(s): str(o) for s, o in rows}


def listed(replica: Replica) -> dict[str, tuple[str | None, bool]]:
    """``GET /sites`` of a replica: site -> (owner, alive)."""
    body = httpx.get(replica.base_url + "/sites", timeout=30).json()
    return {s["id"]: (s["owner"], s["alive"]) for s in body["sites"]}


def wait_for(probe: Callable[[], Any], what: str, deadline_s: float = 30.0, every_s: float = 0.05) -> Any:
    end = time.monotonic() + deadline_s
    while True:
        try:
            value = probe()
        except (httpx.HTTPError, psycopg.Error):
            value = None
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(every_s)


@pytest.fixture
def router() -> Iterator[int]:
    """A zenoh router on a free loopback port (multicast scouting off)."""
    port = free_port()
    with router_session(port):
        yield port


@pytest.fixture
def connect_router(router: int) -> Callable[[], zenoh.Session]:
    return lambda: zenoh.open(session_config(router, mode="client"))


@pytest.fixture
def replicas(tmp_path: Path, pg_url: str, router: int) -> Iterator[Callable[..., Replica]]:  # noqa: F811
    """``replicas(id, **cluster settings)``: a launched replica (not yet waited for); all stopped at the end."""
    made: list[Replica] = []

    def make(replica_id: str, **cluster: float) -> Replica:
        replica = Replica(tmp_path, replica_id, pg_url, router, **cluster).launch()
        made.append(replica)
        return replica

    yield make
    for replica in made:
        if replica.proc is not None and replica.proc.poll() is None:
            stop_process(replica.proc, 30)


def balanced(url: str, *names: str) -> dict[str, str] | None:
    """The lease table once every site has an owner and every replica named owns at least one; else None."""
    table = owners(url)
    if set(table) == set(SITES) and all(n in table.values() for n in names):
        return table
    return None
