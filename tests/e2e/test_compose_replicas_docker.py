"""The scaled deployment run for real: ``docker/compose.replicas.yaml`` in the tests' own Docker engine.

The engine and the project image are the session's (:func:`tests.e2e.conftest.docker_engine`); PostgreSQL
is Debian's ``postgresql-15`` on a debootstrap'd rootfs (:data:`tests.e2e.docker_engine.PG_IMAGE`), and
``tests/e2e/compose.replicas-standin.yaml`` swaps it and the router stand-in in for the two images that
cannot be pulled here.  Then ``docker-compose -f docker/compose.replicas.yaml -f <stand-in> up -d`` and the
checks: both replicas healthy and sharing the two sites, estimates reaching both localizing robots through
the router, a model trained in every site, the dashboard stream of every site answered by either replica
with that site's robots, and a stopped replica's site taken over by the other.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx
import pytest

from client.local import free_port
from tests.api.test_dashboard_events import first_state
from tests.e2e.docker_engine import Engine, build_postgres_image, cache_dir
from tests.e2e.harness import REPO, wait_for
from tests.e2e.test_compose_docker import Deployment, running
from tests.e2e.test_compose_loopback import ROBOT_LINE, ROBOTS, SITES

pytestmark = [pytest.mark.timeout(900)]

FILES = (REPO / "docker" / "compose.replicas.yaml", REPO / "tests" / "e2e" / "compose.replicas-standin.yaml")
REPLICAS = {"replica-a": "a", "replica-b": "b"}


@dataclass
class Replicas(Deployment):
    """The scaled project: two REST doors (``http_port`` is replica a's, ``port_b`` replica b's)."""

    port_b: int = 0

    def url_of(self, name: str) -> str:
        return f"http://127.0.0.1:{self.http_port if name == 'replica-a' else self.port_b}"

    def both_healthy(self) -> bool:
        health = self.health()
        return all(health.get(name) == "healthy" for name in (*REPLICAS, "postgres"))

    def owners(self, name: str) -> dict[str, str | None]:
        """``GET /sites`` of one replica: each site's owner where it is alive."""
        try:
            listed = httpx.get(self.url_of(name) + "/sites", timeout=5.0).json()["sites"]
        except (httpx.TransportError, ValueError, KeyError):
            return {}
        return {s["id"]: s["owner"] if s["alive"] else None for s in listed}


@pytest.fixture(scope="module")
def replicas(docker_engine: Engine) -> Iterator[Replicas]:
    engine = docker_engine
    build_postgres_image(engine, cache_dir())
    ports = {k: str(free_port()) for k in ("BEARLOC_HTTP_PORT", "BEARLOC_HTTP_PORT_B", "BEARLOC_ZENOH_PORT")}
    dep = Replicas(
        engine, f"bearlocrep{os.getpid()}", int(ports["BEARLOC_HTTP_PORT"]), {**engine.env, **ports}, files=FILES,
        port_b=int(ports["BEARLOC_HTTP_PORT_B"]),
    )  # fmt: skip
    with running(dep, dep.both_healthy, "PostgreSQL and both replicas report healthy"):
        yield dep


def test_the_two_replicas_share_the_sites_and_agree_on_their_owners(replicas: Replicas) -> None:
    seen: list[list[dict[str, str | None]]] = []

    def shared() -> dict[str, str | None] | None:
        views = [replicas.owners(name) for name in REPLICAS]
        seen[:] = [views]
        ok = all(set(v) >= set(SITES) and None not in v.values() for v in views)
        return views[0] if ok and views[0] == views[1] and set(views[0].values()) == {"a", "b"} else None

    try:
        owners = wait_for(shared, "each site owned, one by each replica, as both list them", deadline_s=60, every_s=1)
    except AssertionError as e:
        raise AssertionError(f"{e}: GET /sites of a, b: {seen}\n{replicas.logs('replica-a')[-3000:]}") from None
    assert sorted(owners) == sorted(SITES)
    assert "postgres stand-in up" in replicas.logs("postgres")


def test_estimates_reach_every_localizing_robot_and_every_site_is_trained(replicas: Replicas) -> None:
    for service, (site, robot_id, role) in ROBOTS.items():
        if role != "localize":
            continue

        def status(service: str = service) -> dict[str, str] | None:
            for line in reversed(replicas.logs(service).splitlines()):
                if (m := ROBOT_LINE.match(line.strip())) and int(m["est"]) > 0 and m["model"] != "-":
                    return m.groupdict()
            return None

        line = wait_for(status, f"{robot_id}'s ({site}) status line counts estimates", deadline_s=180, every_s=2.0)
        assert line["id"] == robot_id
    for name in REPLICAS:  # every site's models, from either replica (forwarded to the owner where needed)
        for site in SITES:
            models = httpx.get(replicas.url_of(name) + f"/sites/{site}/models", timeout=30.0).json()
            assert models["active"] is not None, (name, site)


def test_the_dashboard_of_either_replica_streams_every_site(replicas: Replicas) -> None:
    for name in REPLICAS:
        r = httpx.get(replicas.url_of(name) + "/", timeout=10.0)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"], name
        for site in SITES:
            want = {robot_id for s, robot_id, _ in ROBOTS.values() if s == site}
            with httpx.Client(base_url=replicas.url_of(name), timeout=30.0) as c:

                def shows(c: httpx.Client = c, site: str = site, want: set[str] = want) -> dict[str, Any] | None:
                    doc = first_state(c, f"/sites/{site}/events")
                    return doc if want <= {r["robot_id"] for r in doc["robots"]} else None

                doc = wait_for(shows, f"{name}'s stream of {site} shows {sorted(want)}", deadline_s=60, every_s=1.0)
                assert doc["site"] == site


def test_a_stopped_replicas_site_moves_to_the_other(replicas: Replicas) -> None:
    """``docker-compose stop replica-a``: replica b owns every site within seconds and answers for all."""
    t0 = time.monotonic()
    replicas.compose("stop", "--timeout", "10", "replica-a")

    def b_owns_all() -> dict[str, str | None] | None:
        owners = replicas.owners("replica-b")
        return owners if set(owners) >= set(SITES) and all(owners[s] == "b" for s in SITES) else None

    wait_for(b_owns_all, "replica b owns every site", deadline_s=30, every_s=0.5)
    replicas.timings["stop_to_owned_s"] = time.monotonic() - t0
    for site in SITES:
        r = httpx.post(replicas.url_of("replica-b") + f"/sites/{site}/localize", json={"bearings": [0.1] * 4})
        assert r.status_code in (200, 422), (site, r.text)  # answered by b itself (lab has 5 landmarks: a 422)
