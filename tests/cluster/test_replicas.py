"""Replicas on one PostgreSQL database: ownership, REST forwarding, zenoh by key, kill -9 failover, no owner."""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import httpx
import psycopg
import zenoh

from client.local import wait_healthy
from tests.api.servers import survey
from tests.api.test_dashboard_events import first_state
from tests.cluster.conftest import SITES, Replica, balanced, listed, owners, wait_for
from tests.site_data import lab_survey


def _start_pair(replicas: Callable[..., Replica], url: str, **cluster: float) -> tuple[Replica, Replica]:
    a, b = replicas("a", **cluster), replicas("b", **cluster)  # started at once
    for r in (a, b):
        wait_healthy(r.base_url, proc=r.proc)
    wait_for(lambda: balanced(url, "a", "b"), "every site owned, by both replicas")
    return a, b


def _train(replica: Replica, site: str) -> None:
    data = survey(12) if site == "paper" else lab_survey(12)
    with replica.client() as c:
        assert c.post(f"/sites/{site}/observations", json={"observations": data}).status_code == 202
        assert c.post(f"/sites/{site}/models/train", json={}).status_code == 200


def test_two_replicas_started_at_once_end_with_one_owner_per_site(replicas: Any, pg_url: str) -> None:
    a, b = _start_pair(replicas, pg_url)
    table = owners(pg_url)
    assert sorted(table) == sorted(SITES)

    def agree() -> bool:
        want = {site: (owner, True) for site, owner in owners(pg_url).items()}
        return listed(a) == want and listed(b) == want

    wait_for(agree, "GET /sites on both replicas names the lease table's owners, alive")


def test_rest_on_a_non_owner_answers_as_the_owner_and_stores_writes_once(replicas: Any, pg_url: str) -> None:
    a, b = _start_pair(replicas, pg_url)
    by_id = {"a": a, "b": b}
    _train(a, "paper")
    table = owners(pg_url)
    owner, other = by_id[table["paper"]], by_id["b" if table["paper"] == "a" else "a"]
    query = {"bearings": [-1.86, -1.28, 1.28, 1.86]}
    for method, path, body in [
        ("POST", "/sites/paper/localize", query),
        ("POST", "/localize", query),
        ("GET", "/sites/paper/models", None),
        ("GET", "/models", None),
        ("POST", "/sites/paper/localize", {"bearings": [1.0, 1.0]}),  # a 422, also unchanged
        ("GET", "/sites/paper/models/99/report", None),  # a 404
    ]:
        direct = httpx.request(method, owner.base_url + path, json=body, timeout=30)
        forwarded = httpx.request(method, other.base_url + path, json=body, timeout=30)
        assert (forwarded.status_code, forwarded.content) == (direct.status_code, direct.content), path
        assert forwarded.headers["content-type"] == direct.headers["content-type"]
    metrics = httpx.get(other.base_url + "/metrics", timeout=30).text  # forwarded requests under their routes
    counted = [line for line in metrics.splitlines() if line.startswith("bearloc_http_requests_total{")]
    for route, status in [("/sites/{site}/localize", 200), ("/localize", 200), ("/sites/{site}/localize", 422)]:
        assert f'{{method="POST",route="{route}",status="{status}"}} 1.0' in "\n".join(counted), counted
    assert not any('route="unmatched"' in line for line in counted), counted
    before = httpx.get(owner.base_url + "/sites/paper/observations", params={"robot": "fw"}).json()["observations"]
    obs = [dict(o, robot_id="fw", t=1000.0 + i) for i, o in enumerate(survey(1))]
    r = httpx.post(other.base_url + "/sites/paper/observations", json={"observations": obs}, timeout=30)
    assert r.status_code == 202, r.text
    after = httpx.get(owner.base_url + "/sites/paper/observations", params={"robot": "fw"}).json()["observations"]
    assert len(after) - len(before) == len(obs)


def test_zenoh_observations_and_queries_reach_the_owner_by_key(
    replicas: Any, pg_url: str, connect_router: Callable[[], zenoh.Session]
) -> None:
    a, b = _start_pair(replicas, pg_url)
    _train(a, "lab")
    key = "bearloc/sites/lab/robot/zr/observation"
    sent = [dict(o, robot_id="zr", t=float(i)) for i, o in enumerate(lab_survey(2))]
    with connect_router() as session:
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for obs in sent:
            pub.put(json.dumps(obs))

        def stored() -> bool:
            rows = httpx.get(b.base_url + "/sites/lab/observations", params={"robot": "zr", "limit": 1000}).json()
            return len(rows["observations"]) == len(sent)

        wait_for(stored, "every published observation stored")
        time.sleep(0.5)  # then nothing more arrives: stored once, not once per replica
        assert stored()
        replies = list(session.get("bearloc/sites/lab/localize", payload=json.dumps({"bearings": sent[0]["bearings"]})))
        assert len(replies) == 1 and replies[0].ok is not None
        assert "cell" in json.loads(replies[0].ok.payload.to_bytes())


def test_kill9_of_an_owner_moves_its_sites_within_5_s_and_loses_nothing_acknowledged(
    replicas: Any, pg_url: str
) -> None:
    a, b = _start_pair(replicas, pg_url)
    table = owners(pg_url)
    victim_id = table["paper"]
    victim, survivor = (a, b) if victim_id == "a" else (b, a)
    theirs = [s for s, o in table.items() if o == survivor.replica_id]
    assert theirs, "the survivor owns a site of its own"
    acked: list[float] = []
    errors: list[str] = []
    stop = threading.Event()

    def write() -> None:  # the robot, over REST on the survivor (forwarded while the victim owns paper)
        i = 0
        with survivor.client() as c:
            while not stop.is_set():
                obs = dict(survey(1)[i % 15], robot_id="k9", t=float(i))
                try:
                    if c.post("/sites/paper/observations", json=obs).status_code == 202:
                        acked.append(float(i))
                except httpx.HTTPError:
                    pass
                i += 1

    def watch() -> None:  # the survivor's own sites never error
        with survivor.client() as c:
            while not stop.is_set():
                for site in theirs:
                    r = c.get(f"/sites/{site}/models")
                    if r.status_code != 200:
                        errors.append(f"{site}: {r.status_code} {r.text}")

    threads = [threading.Thread(target=f, daemon=True) for f in (write, watch)]
    for t in threads:
        t.start()
    wait_for(lambda: len(acked) >= 20, "writes acknowledged before the kill")
    victim.kill9()
    killed = time.monotonic()
    wait_for(lambda: listed(survivor)["paper"] == (survivor.replica_id, True), "the survivor owns paper", 10, 0.02)
    took = time.monotonic() - killed
    n = len(acked)
    wait_for(lambda: len(acked) > n + 5, "writes acknowledged after the failover")
    stop.set()
    for t in threads:
        t.join(30)
    print(f"failover took {took:.2f} s")
    assert took < 5.0, f"failover took {took:.2f} s"
    assert errors == []
    with psycopg.connect(pg_url, autocommit=True) as conn:
        rows = conn.execute("SELECT t FROM bearloc.observations WHERE robot_id = 'k9'").fetchall()
    stored = [float(t) for (t,) in rows]
    assert set(acked) <= set(stored) and len(stored) == len(set(stored))


def test_a_site_without_a_live_owner_is_503_naming_it_within_a_second(replicas: Any, pg_url: str) -> None:
    a, b = _start_pair(replicas, pg_url, lease_s=60.0, renew_s=1.0)
    table = owners(pg_url)
    victim_id = table["paper"]
    victim, survivor = (a, b) if victim_id == "a" else (b, a)
    victim.kill9()  # its lease lasts a minute: nobody takes paper over during the test
    wait_for(lambda: listed(survivor)["paper"] == (victim_id, False), "paper shown without a live owner")
    started = time.monotonic()
    r = httpx.post(survivor.base_url + "/sites/paper/localize", json={"bearings": [1.0, 1.0, 1.0, 1.0]}, timeout=30)
    took = time.monotonic() - started
    assert r.status_code == 503
    (item,) = r.json()["detail"]
    assert item["loc"] == ["path", "site"] and "'paper'" in item["msg"]
    assert took < 2.0, took


def test_replica_mode_without_a_database_url_refuses_to_start_with_one_line(tmp_path: Any) -> None:
    import os
    import subprocess
    import sys

    env = {**os.environ, "BEARLOC_CLUSTER__REPLICA_ID": "a", "BEARLOC_STORE__PATH": str(tmp_path / "x.db")}
    env.pop("BEARLOC_STORE__URL", None)
    done = subprocess.run([sys.executable, "-m", "service"], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith("bearloc serve: invalid settings: ")
    assert line.endswith("cluster.replica_id needs store.url: replicas share one PostgreSQL database")


def test_the_dashboard_streams_every_site_from_either_replica(replicas: Any, pg_url: str) -> None:
    """The page's stream of a site owned by the other replica relays the owner's state: its robots and model."""
    a, b = _start_pair(replicas, pg_url)
    by_id = {"a": a, "b": b}
    _train(a, "lab")
    owner_id = owners(pg_url)["lab"]
    owner, other = by_id[owner_id], by_id["b" if owner_id == "a" else "a"]
    with other.client() as c:  # a robot of the lab, through the replica that does not own it
        obs = [dict(o, robot_id="dash", t=float(i)) for i, o in enumerate(lab_survey(1)[:5])]
        assert c.post("/sites/lab/observations", json={"observations": obs}).status_code == 202
    for replica in (owner, other):
        for path in ("/sites/lab/events", "/events?site=lab"):
            with replica.client() as c:

                def shows_the_robot(path: str = path, c: httpx.Client = c) -> dict[str, Any] | None:
                    doc = first_state(c, path)
                    return doc if any(r["robot_id"] == "dash" for r in doc["robots"]) else None

                doc = wait_for(shows_the_robot, f"{path} on {replica.replica_id} shows the lab's robot")
                assert doc["site"] == "lab" and doc["model"]["active"] and doc["model"]["version"] >= 1
    with owner.client() as c:  # the state document itself, from either replica, is the owner's
        direct = c.get("/sites/lab/dashboard/state").json()
    relayed = httpx.get(other.base_url + "/sites/lab/dashboard/state", timeout=30).json()
    assert relayed["site"] == direct["site"] == "lab" and relayed["n_robots"] == direct["n_robots"] >= 1
    assert httpx.get(other.base_url + "/sites/nowhere/events", timeout=30).status_code == 404


def test_a_replica_that_joins_later_gets_its_share_by_hand_over_and_every_site_keeps_answering(
    replicas: Any, pg_url: str
) -> None:
    """Replica a alone owns every site; b joins, and a hands sites over one per tick until each holds its share
    (3 sites, 2 replicas: 2 and 1).  Meanwhile a client asks a for every site: each answer is the owner's 200, or
    a 503 naming the site for the moment a moving site has no live owner (``no_owner``; ``not_owned`` for a request
    its old owner took just before it let go), never another error."""
    a = replicas("a")
    wait_healthy(a.base_url, proc=a.proc)
    wait_for(lambda: owners(pg_url) == dict.fromkeys(SITES, "a"), "replica a alone owns every site")
    for site in ("paper", "lab"):
        _train(a, site)
    query = {"paper": [-1.86, -1.28, 1.28, 1.86], "lab": lab_survey(1)[0]["bearings"]}
    statuses: list[tuple[str, int, str]] = []
    stop = threading.Event()

    def ask() -> None:
        with httpx.Client(base_url=a.base_url, timeout=30) as c:
            while not stop.is_set():
                for site, bearings in query.items():
                    r = c.post(f"/sites/{site}/localize", json={"bearings": bearings})
                    statuses.append((site, r.status_code, r.text))

    asker = threading.Thread(target=ask, daemon=True)
    asker.start()
    try:
        b = replicas("b")
        wait_healthy(b.base_url, proc=b.proc)
        table = wait_for(lambda: balanced(pg_url, "a", "b"), "b takes its share")
        time.sleep(1.0)  # a few more answers once balanced
    finally:
        stop.set()
        asker.join(30)
    assert sorted(Counter(table.values()).values()) == [1, 2], table
    want = {site: (owner, True) for site, owner in owners(pg_url).items()}
    wait_for(lambda: listed(a) == want and listed(b) == want, "both replicas list the new owners, alive")
    assert statuses and all(code in (200, 503) for _, code, _ in statuses), [s for s in statuses if s[1] != 200][:3]
    for site, code, text in statuses:
        if code == 503:
            assert f"'{site}'" in text and ("no_owner" in text or "not_owned" in text), text
    moved = [site for site, owner in table.items() if owner == "b" and site in query]
    for site in moved:  # answered through a, by b, after the move
        assert any(s == site and code == 200 for s, code, _ in statuses[-20:]), (site, statuses[-20:])
