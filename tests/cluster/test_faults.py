"""Faults in replica mode, with real processes: the PostgreSQL server restarted (an outage shorter than the lease,
and one longer, which fences every site off), and the zenoh router restarted.

Robots keep writing through both replicas the whole time; what each write got back is recorded, and at the end
every acknowledged write is counted in the database: exactly once.  Recovery is waited for with deadlines and
measured (printed), never slept for.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import psycopg
import pytest
import zenoh

from client.local import free_port
from service.store.pg_schema import MAIN_SCHEMA, site_schema
from tests.api.servers import survey
from tests.cluster.conftest import SITES, Replica, balanced, owners, wait_for
from tests.cluster.test_replicas import _start_pair, _train
from tests.pg_cluster import Cluster
from tests.site_data import lab_survey
from tests.zenoh.conftest import router_session, session_config

#: each site's observations (paper has 4 landmarks, lab and hall the lab's 5)
BODIES = {"paper": survey(1), "lab": lab_survey(1), "hall": lab_survey(1, seed=3)}


@dataclass
class Writes:
    """What the robots' REST writes got: acknowledged ``t`` per site, and every refusal (when, site, status, body)."""

    acked: dict[str, list[tuple[float, float]]] = field(default_factory=lambda: {s: [] for s in SITES})
    refused: list[tuple[float, str, int, Any, str | None]] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)
    #: when the database server was back (monotonic)
    restarted: float = 0.0

    def acked_since(self, site: str, since: float) -> int:
        return sum(1 for at, _ in self.acked[site] if at > since)

    def refused_since(self, since: float, site: str | None = None) -> list[tuple[float, str, int, Any, str | None]]:
        return [r for r in self.refused if r[0] > since and (site is None or r[1] == site)]


@contextlib.contextmanager
def robots(a: Replica, b: Replica) -> Iterator[Writes]:
    """One robot per site (``pg-{site}``), posting one observation at a time, in turn to ``a`` and ``b`` (one of
    them forwards it to the owner), until the block ends."""
    writes, stop = Writes(), threading.Event()

    def write(site: str) -> None:
        i = 0
        with httpx.Client(timeout=30) as c:
            while not stop.is_set():
                i += 1
                obs = dict(BODIES[site][i % len(BODIES[site])], robot_id=f"pg-{site}", t=float(i))
                url = (a, b)[i % 2].base_url + f"/sites/{site}/observations"
                try:
                    r = c.post(url, json=obs)
                except httpx.HTTPError as e:
                    writes.failed.append(f"{site} t={i}: {e!r}")
                    continue
                now = time.monotonic()
                if r.status_code in (201, 202):
                    writes.acked[site].append((now, float(i)))
                else:
                    body = r.json() if r.headers.get("content-type", "").startswith("application/json") else r.text
                    writes.refused.append((now, site, r.status_code, body, r.headers.get("retry-after")))
                    time.sleep(0.05)  # a robot backs off a little after a 503

    threads = [threading.Thread(target=write, args=(s,), daemon=True) for s in SITES]
    for t in threads:
        t.start()
    try:
        yield writes
    finally:
        stop.set()
        for t in threads:
            t.join(60)


def _alive_owners(replica: Replica) -> dict[str, str | None]:
    """``GET /sites`` of a replica: site -> its alive owner (``None``: none alive)."""
    body = httpx.get(replica.base_url + "/sites", timeout=30).json()
    return {s["id"]: s["owner"] if s["alive"] else None for s in body["sites"]}


def _settled(url: str, a: Replica, b: Replica) -> bool:
    """Every site leased to one replica, both replicas own one, and both list exactly those owners as alive."""
    table = balanced(url, "a", "b")
    return table is not None and _alive_owners(a) == table and _alive_owners(b) == table


def _check_exactly_once(url: str, writes: Writes) -> dict[str, int]:
    """Every acknowledged write is in the database once; the rows per robot."""
    counts = {}
    with psycopg.connect(url, autocommit=True) as conn:
        for site in SITES:
            schema = MAIN_SCHEMA if site == "paper" else site_schema(site)
            query = f'SELECT t FROM "{schema}".observations WHERE robot_id = %s'
            rows = conn.execute(query, (f"pg-{site}",)).fetchall()
            stored = [float(t) for (t,) in rows]
            acked = {t for _, t in writes.acked[site]}
            assert len(stored) == len(set(stored)), f"{site}: a write stored twice"
            assert acked <= set(stored), f"{site}: acknowledged but not stored: {sorted(acked - set(stored))[:5]}"
            counts[site] = len(stored)
    return counts


def _store_reason(body: Any) -> str:
    """The reason of a ``store_unavailable`` 503 body (fails on any other body)."""
    (item,) = body["detail"]
    assert item["type"] == "store_unavailable", body
    assert item["msg"].startswith("store unavailable: ") and len(item["msg"]) > len("store unavailable: "), body
    return str(item["msg"])


def _restart_database(
    pg_cluster: Cluster, url: str, a: Replica, b: Replica, *, fenced: bool
) -> tuple[Writes, dict[str, float]]:
    """Robots write while the server stops; with ``fenced``, it stays down until both replicas have dropped every
    site, else until each site's writes got two 503s; then it starts again and the cluster is waited for to settle.
    The writes and the times measured."""
    times: dict[str, float] = {}
    with robots(a, b) as writes:
        wait_for(lambda: all(len(writes.acked[s]) >= 5 for s in SITES), "writes acknowledged before the outage")
        stopped = time.monotonic()
        pg_cluster.stop()
        try:
            # two in a row: one asked of the owner, one forwarded to it
            wait_for(lambda: all(len(writes.refused_since(stopped, s)) >= 2 for s in SITES), "503s on every site", 20)
            if fenced:
                nobody = dict.fromkeys(SITES)
                wait_for(lambda: _alive_owners(a) == nobody and _alive_owners(b) == nobody, "every site fenced off", 20)
                times["fenced"] = time.monotonic() - stopped
                fence_seen = time.monotonic()
                wait_for(lambda: all(writes.refused_since(fence_seen, s) for s in SITES), "503s after the fencing")
        finally:
            times["down"] = time.monotonic() - stopped
            pg_cluster.start()
        restarted = writes.restarted = time.monotonic()
        wait_for(lambda: _settled(url, a, b), "every site owned by one live replica again", 20)
        times["owned"] = time.monotonic() - restarted
        mark = time.monotonic()
        try:
            wait_for(lambda: all(writes.acked_since(s, mark) >= 3 for s in SITES), "writes acknowledged again", 20)
        except AssertionError as e:
            raise AssertionError(f"{e}; the last refusals: {writes.refused[-4:]}") from None
        first = [min(at for at, _ in writes.acked[s] if at > restarted) for s in SITES]
        times["writes"] = max(first) - restarted
    assert writes.failed == [], writes.failed[:5]
    return writes, times


def test_a_database_restart_shorter_than_the_lease_503s_writes_with_the_reason_and_loses_nothing(
    replicas: Any, pg_url: str, pg_cluster: Cluster
) -> None:
    a, b = _start_pair(replicas, pg_url, lease_s=10.0, renew_s=1.0)
    before = owners(pg_url)
    writes, times = _restart_database(pg_cluster, pg_url, a, b, fenced=False)
    print(f"short outage: {times}")
    assert owners(pg_url) == before, "an outage shorter than the lease moves no site"
    refused = writes.refused
    assert refused, "writes during the outage were refused"
    for _, site, status, body, retry in refused:
        assert status == 503 and retry is not None, (site, status, body)
        _store_reason(body)  # the owner's answer (forwarded unchanged by the other replica): the server's reason
    counts = _check_exactly_once(pg_url, writes)
    assert all(counts[s] >= 8 for s in SITES), counts


def test_a_database_restart_longer_than_the_lease_fences_every_site_then_the_replicas_reclaim_them(
    replicas: Any, pg_url: str, pg_cluster: Cluster
) -> None:
    a, b = _start_pair(replicas, pg_url, lease_s=3.0, renew_s=1.0)
    writes, times = _restart_database(pg_cluster, pg_url, a, b, fenced=True)
    print(f"long outage: {times}")
    kinds = set()
    for at, site, status, body, retry in writes.refused:
        assert status == 503 and retry is not None, (site, status, body)
        (item,) = body["detail"]
        kinds.add(item["type"])
        if item["type"] == "no_owner":  # fenced off: no owner, and while the database is down the replica says why
            assert item["loc"] == ["path", "site"] and f"'{site}'" in item["msg"], body
            # (once it is back, a site may have no owner for the moment its new owner takes to serve it)
            assert at > writes.restarted or "cannot reach the database: " in item["msg"], body
        elif item["type"] == "not_owned":  # a request the fence overtook: its site dropped while it was on its way
            assert item["loc"] == ["path", "site"] and f"'{site}'" in item["msg"], body
        else:
            _store_reason(body)
    assert "no_owner" in kinds, kinds
    _check_exactly_once(pg_url, writes)


def _dropped_store_failed(replica: Replica) -> float:
    """The replica's count of zenoh observations it could not store (``store_failed``)."""
    for line in httpx.get(replica.base_url + "/metrics", timeout=30).text.splitlines():
        if line.startswith("bearloc_bad_samples_dropped_total{") and 'reason="store_failed"' in line:
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_zenoh_observations_during_a_database_restart_are_stored_once_or_counted_and_never_acknowledged(
    replicas: Any, pg_url: str, pg_cluster: Cluster, router: int
) -> None:
    """A robot keeps publishing on its site's key while the server restarts: every observation that got its
    estimate (the acknowledgment over zenoh) is stored once; every other one is counted ``store_failed`` by the
    owner; estimates resume by themselves once the server is back."""
    a, b = _start_pair(replicas, pg_url, lease_s=10.0, renew_s=1.0)  # shorter than the lease: no site moves
    _train(a, "lab")
    owner = {"a": a, "b": b}[owners(pg_url)["lab"]]
    robot, body = "zo-outage", BODIES["lab"][0]
    published: list[float] = []
    acked: set[float] = set()
    session = zenoh.open(session_config(router, mode="client"))
    try:
        pub = session.declare_publisher(
            f"bearloc/sites/lab/robot/{robot}/observation", congestion_control=zenoh.CongestionControl.BLOCK
        )
        estimates = session.declare_subscriber(
            f"bearloc/sites/lab/robot/{robot}/estimate", zenoh.handlers.FifoChannel(100_000)
        )

        def drain() -> None:
            while (sample := estimates.handler.try_recv()) is not None:
                acked.add(float(json.loads(sample.payload.to_bytes())["t"]))

        def publish_until(done: Any, what: str, deadline_s: float = 30.0) -> None:
            end = time.monotonic() + deadline_s
            while not done():
                assert time.monotonic() < end, f"never happened: {what}"
                published.append(float(len(published) + 1))
                pub.put(json.dumps(dict(body, robot_id=robot, t=published[-1])))
                time.sleep(0.02)
                drain()

        publish_until(lambda: len(acked) >= 10, "estimates before the outage")
        pg_cluster.stop()
        try:
            stopped_at = len(published)
            publish_until(lambda: len(published) >= stopped_at + 50, "publishing during the outage")
        finally:
            pg_cluster.start()
        acked_before = len(acked)
        publish_until(lambda: len(acked) >= acked_before + 10, "estimates again after the outage")
        time.sleep(0.5)
        drain()
    finally:
        session.close()

    def stored() -> list[float]:
        with psycopg.connect(pg_url, autocommit=True) as conn:
            query = f'SELECT t FROM "{site_schema("lab")}".observations WHERE robot_id = %s'
            return [float(t) for (t,) in conn.execute(query, (robot,)).fetchall()]

    # every published observation ends stored or counted (the last ones may still be on their way)
    wait_for(lambda: len(stored()) + _dropped_store_failed(owner) == len(published), "stored + counted = published")
    rows = stored()
    assert len(rows) == len(set(rows)), "an observation stored twice"
    assert acked <= set(rows), f"acknowledged but not stored: {sorted(acked - set(rows))[:5]}"
    assert len(rows) < len(published), "the outage refused some observations"


# -- the router ----------------------------------------------------------------------------


class Router:
    """A router-mode session on a fixed port that can be closed and opened again on the same endpoint."""

    def __init__(self) -> None:
        self.port = free_port()
        self.session: zenoh.Session | None = router_session(self.port)

    def open(self) -> None:
        assert self.session is None
        self.session = router_session(self.port)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


@pytest.fixture
def restartable() -> Iterator[Router]:
    r = Router()
    try:
        yield r
    finally:
        r.close()


@pytest.fixture
def router(restartable: Router) -> int:
    """The replicas' router (this module's: restartable)."""
    return restartable.port


def _answered(pub: zenoh.Publisher, estimates: Any, robot: str, t: list[float], deadline_s: float) -> float:
    """Publish observations (``t`` increasing) until one gets its estimate; the answered ``t``."""
    body = BODIES["paper"][0]
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        t[0] += 1
        with contextlib.suppress(zenoh.ZError):
            pub.put(json.dumps(dict(body, robot_id=robot, t=t[0])))
        stop = time.monotonic() + 0.25
        while time.monotonic() < stop:
            sample = estimates.try_recv()
            if sample is not None:
                return float(json.loads(sample.payload.to_bytes())["t"])
            time.sleep(0.01)
    raise AssertionError(f"{robot} was never answered")


def test_a_router_restart_replicas_and_robot_resume_without_restarting(
    replicas: Any, pg_url: str, restartable: Router
) -> None:
    a, b = _start_pair(replicas, pg_url)
    _train(a, "paper")
    by_id = {"a": a, "b": b}
    owner_id = owners(pg_url)["paper"]
    owner, other = by_id[owner_id], by_id["b" if owner_id == "a" else "a"]
    robot, t = "zr-restart", [0.0]
    query = {"bearings": [-1.86, -1.28, 1.28, 1.86]}
    direct = httpx.post(owner.base_url + "/sites/paper/localize", json=query, timeout=30)
    assert direct.status_code == 200
    session = zenoh.open(session_config(restartable.port, mode="client"))
    try:
        pub = session.declare_publisher(
            f"bearloc/sites/paper/robot/{robot}/observation", congestion_control=zenoh.CongestionControl.BLOCK
        )
        estimates = session.declare_subscriber(
            f"bearloc/sites/paper/robot/{robot}/estimate", zenoh.handlers.FifoChannel(4096)
        )
        before = _answered(pub, estimates.handler, robot, t, 20)

        restartable.close()  # every client loses its only link: the owner tokens go from both replicas' views
        nobody = dict.fromkeys(SITES)
        wait_for(lambda: _alive_owners(a) == nobody and _alive_owners(b) == nobody, "the owner tokens gone", 20)
        restartable.open()  # a new router on the same endpoint
        restarted = time.monotonic()
        while estimates.handler.try_recv() is not None:
            pass
        after = _answered(pub, estimates.handler, robot, t, 30)
        took_zenoh = time.monotonic() - restarted
        assert after > before

        def forwarded() -> bool:
            r = httpx.post(other.base_url + "/sites/paper/localize", json=query, timeout=30)
            return (r.status_code, r.content) == (direct.status_code, direct.content)

        wait_for(forwarded, "REST forwarded to the owner again", 20)
        took_rest = time.monotonic() - restarted
        wait_for(lambda: _settled(pg_url, a, b), "both replicas see every owner alive again", 20)
        took_tokens = time.monotonic() - restarted
        print(f"router restart: estimates {took_zenoh:.2f} s, forwarding {took_rest:.2f} s, tokens {took_tokens:.2f} s")
        stored = httpx.get(other.base_url + "/sites/paper/observations", params={"robot": robot, "limit": 1000})
        assert stored.status_code == 200
        ts = [o["t"] for o in stored.json()["observations"]]
        assert after in ts and len(ts) == len(set(ts)), "stored by the owner, once"
    finally:
        session.close()
