"""The compose demo, run for real: ``docker/compose.yaml`` in a Docker engine this test starts itself.

The engine and the images come from :mod:`tests.e2e.docker_engine` (its own ``dockerd``; the base image
debootstrap'd from Debian's packages; the project image from a wheelhouse made here with ``pip wheel``),
shared by the session (:func:`tests.e2e.conftest.docker_engine`).  **Router**: ``eclipse/zenoh`` cannot be
pulled; ``tests/e2e/compose.router-standin.yaml`` replaces only that service by the project image running a
zenoh session in router mode from ``docker/zenoh-router.json5``.

Then ``docker-compose -f docker/compose.yaml -f <stand-in> -p <unique> up -d`` (Debian's docker-compose)
and the checks, in order (each test also waits for what it needs, so one can run alone), every one for both
sites the compose file runs (the paper's room and the lab, its document mounted from ``docker/sites/``).
Measured on 2 shared cores (docs/docker.md): warm (rootfs and wheelhouse cached) 1 min 47 s on a quiet
machine, 6 min under a load average of 12-17; cold 8.5-9 min under load.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import pytest

from client.http import HttpClient
from client.local import free_port
from service import wire
from service.core.site import load_site_file
from service.core.world import World, paper_world
from tests.e2e.docker_engine import Engine, run
from tests.e2e.harness import REPO, wait_for
from tests.e2e.test_compose_loopback import ROBOT_LINE, ROBOTS, SITES

pytestmark = [pytest.mark.timeout(900)]

STANDIN = REPO / "tests" / "e2e" / "compose.router-standin.yaml"
#: the lab's data, beside the main store (/data/bearloc.db) on the same volume (service/sites.py)
LAB_DB = "/data/bearloc.sites/lab.db"
UP_S = 240.0  # first health: the service's start (numba kernels load from the image's cache) on a busy VM

# -- the deployment ---------------------------------------------------------------------------------------


@dataclass
class Deployment:
    """One compose project in the test's engine: ``files`` (the compose file and its stand-in override) under
    ``project``, its REST door on ``http_port``."""

    engine: Engine
    project: str
    http_port: int
    env: dict[str, str]
    timings: dict[str, float] = field(default_factory=dict)
    files: tuple[Path, ...] = (REPO / "docker" / "compose.yaml", STANDIN)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def compose(self, *args: str, timeout: float = 240) -> str:
        files = [arg for f in self.files for arg in ("-f", str(f))]
        return run(["docker-compose", "-p", self.project, *files, *args], env=self.env, timeout=timeout, cwd=REPO)

    def container(self, service: str) -> str:
        ids = self.compose("ps", "-q", service, timeout=60).split()
        assert len(ids) == 1, f"{service}: containers {ids}"
        return ids[0]

    def inspect(self, service: str) -> dict[str, Any]:
        doc: list[dict[str, Any]] = json.loads(self.engine.docker("inspect", self.container(service)))
        return doc[0]

    def health(self) -> dict[str, str | None]:
        """Each container's health status (None: it has no health check)."""
        out: dict[str, str | None] = {}
        ids = self.compose("ps", "-q", timeout=60).split()
        for doc in json.loads(self.engine.docker("inspect", *ids)) if ids else []:
            name = doc["Config"]["Labels"]["com.docker.compose.service"]
            out[name] = (doc["State"].get("Health") or {}).get("Status")
        return out

    def get(self, path: str) -> Any:
        try:
            r = httpx.get(self.url + path, timeout=5.0)
        except httpx.TransportError:
            return None
        return r.json() if r.status_code == 200 and "json" in r.headers.get("content-type", "") else None

    def service_healthy(self) -> bool:
        return self.health().get("service") == "healthy"

    def robots(self, site: str) -> dict[str, dict[str, Any]]:
        doc = self.get(f"/sites/{site}/robots")
        return {r["robot_id"]: r for r in doc["robots"]} if doc else {}

    def robot(self, site: str, robot_id: str) -> dict[str, Any] | None:
        return self.robots(site).get(robot_id)

    def models(self, site: str) -> dict[str, Any] | None:
        """``GET /sites/{site}/models`` once it has an active version, else None."""
        doc = self.get(f"/sites/{site}/models")
        return doc if doc and doc["active"] is not None else None

    def logs(self, service: str) -> str:
        cmd = ["docker", "logs", self.container(service)]
        return subprocess.run(cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True).stdout


@contextlib.contextmanager
def running(dep: Deployment, healthy: Callable[[], bool], what: str) -> Iterator[Deployment]:
    """``up -d`` the project, wait (:data:`UP_S`) for ``healthy()`` (``what`` names it), yield it; ``down -v`` at the
    end while the engine runs, and print the timings."""
    t0 = time.monotonic()
    try:
        dep.compose("up", "-d")
        wait_for(healthy, what, deadline_s=UP_S, every_s=1.0)
        dep.timings["healthy_s"] = time.monotonic() - t0
        yield dep
    finally:
        if dep.engine.proc.poll() is None:
            with contextlib.suppress(AssertionError, subprocess.TimeoutExpired):
                dep.compose("down", "-v", "--timeout", "5", timeout=120)
        print(f"\n{dep.project} in docker, timings: {dep.timings}, total {time.monotonic() - t0:.0f} s")


@pytest.fixture(scope="module")
def deployment(docker_engine: Engine) -> Iterator[Deployment]:
    engine = docker_engine
    ports = {"BEARLOC_HTTP_PORT": str(free_port()), "BEARLOC_ZENOH_PORT": str(free_port())}
    dep = Deployment(engine, f"bearloce2e{os.getpid()}", int(ports["BEARLOC_HTTP_PORT"]), {**engine.env, **ports})
    with running(dep, dep.service_healthy, "the service container reports healthy"):
        yield dep


# -- the checks -------------------------------------------------------------------------------------------


def test_the_service_is_healthy_and_no_container_is_unhealthy(deployment: Deployment) -> None:
    wait_for(deployment.service_healthy, "service healthy", deadline_s=UP_S, every_s=1.0)
    health = deployment.health()
    assert set(health) == {"router", "service", "trainer", *ROBOTS}, health
    assert health["service"] == "healthy"
    # the health check is the service's alone: the other containers have none, so none reads unhealthy
    assert {k: v for k, v in health.items() if k != "service"} == dict.fromkeys(health.keys() - {"service"})
    assert "zenoh router stand-in up" in deployment.logs("router")


def _survey_ids(site: str) -> list[str]:
    return [robot_id for s, robot_id, role in ROBOTS.values() if s == site and role == "survey"]


def test_every_sites_robots_are_alive_through_the_router(deployment: Deployment) -> None:
    for site in SITES:
        ids = [robot_id for s, robot_id, _ in ROBOTS.values() if s == site]

        def all_alive(site: str = site, ids: list[str] = ids) -> dict[str, dict[str, Any]] | None:
            robots = deployment.robots(site)
            return robots if all(robots.get(r, {}).get("alive") for r in ids) else None

        robots = wait_for(all_alive, f"GET /sites/{site}/robots shows {ids} alive", deadline_s=120, every_s=1.0)
        for robot_id in _survey_ids(site):
            assert robots[robot_id]["n_observations"] > 0, (site, robot_id)  # the survey robot's data is stored


def test_the_trainer_trains_a_model_in_every_site(deployment: Deployment) -> None:
    for site in SITES:
        models = wait_for(
            partial(deployment.models, site), f"GET /sites/{site}/models has an active version",
            deadline_s=180, every_s=1.0,
        )  # fmt: skip
        assert models["active"] in {m["version"] for m in models["models"]}, site


def test_estimates_reach_every_localizing_robot(deployment: Deployment) -> None:
    for service, (site, robot_id, role) in ROBOTS.items():
        if role != "localize":
            continue

        def status(service: str = service) -> dict[str, str] | None:
            for line in reversed(deployment.logs(service).splitlines()):
                if (m := ROBOT_LINE.match(line.strip())) and int(m["est"]) > 0 and m["model"] != "-":
                    return m.groupdict()
            return None

        line = wait_for(status, f"{robot_id}'s ({site}) status line counts estimates", deadline_s=180, every_s=2.0)
        assert line["id"] == robot_id and line["role"] == "localize"


def test_the_dashboard_and_the_api_docs_answer_on_the_published_port(deployment: Deployment) -> None:
    for path in ("/", "/docs"):
        r = httpx.get(deployment.url + path, timeout=10.0)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"], (path, r.status_code)
    assert "bearloc" in httpx.get(deployment.url + "/", timeout=10.0).text.lower()


def _survey_counts(deployment: Deployment) -> dict[tuple[str, str], int] | None:
    """Each survey robot's stored observation count, once every one has some."""
    counts = {}
    for site in SITES:
        robots = deployment.robots(site)
        for robot_id in _survey_ids(site):
            if not robots.get(robot_id, {}).get("n_observations"):
                return None
            counts[site, robot_id] = robots[robot_id]["n_observations"]
    return counts


def test_down_then_up_keeps_both_sites_data_and_models(deployment: Deployment) -> None:
    models = {site: wait_for(partial(deployment.models, site), f"a model in {site}") for site in SITES}
    before = wait_for(lambda: _survey_counts(deployment), "every survey robot's data")
    t0 = time.monotonic()
    deployment.compose("down", "--timeout", "5")  # no -v: the named volume stays
    assert deployment.compose("ps", "-q", timeout=60).split() == []
    deployment.compose("up", "-d")
    wait_for(deployment.service_healthy, "service healthy again after down/up", deadline_s=UP_S, every_s=1.0)
    deployment.timings["down_up_s"] = time.monotonic() - t0
    # the lab's data is its own file beside the main store, on the same volume
    deployment.engine.docker("exec", deployment.container("service"), "test", "-s", LAB_DB)
    for site in SITES:
        after_models = wait_for(partial(deployment.models, site), f"GET /sites/{site}/models after up")
        # the model that was active is still stored (the trainer may have activated newer ones since)
        assert models[site]["active"] in {m["version"] for m in after_models["models"]}, site
        assert after_models["active"] >= models[site]["active"], site
    after = wait_for(lambda: _survey_counts(deployment), "every survey robot's data after up")
    for key, n in before.items():
        assert after[key] >= n, key


def test_a_crashed_service_comes_back_by_its_restart_policy_with_nothing_acknowledged_lost(
    deployment: Deployment,
) -> None:
    """SIGKILL of the service container's process (a crash), then the ``unless-stopped`` policy restarts it.

    ``docker kill`` would be a *manual* stop for Docker, which every restart policy ignores (the
    container stays exited), so the crash is the process dying under the engine, killed from the host
    by its pid, as the kernel's OOM killer would.
    """
    wait_for(deployment.service_healthy, "service healthy", deadline_s=UP_S, every_s=1.0)
    worlds: dict[str, World] = {"paper": paper_world(), "lab": load_site_file(REPO / "docker/sites/lab.json").world}
    acknowledged = dict.fromkeys(SITES, 0)
    for site in SITES:
        world = worlds[site]
        cells = world.cell_centres()
        with HttpClient(deployment.url, site=site) as http:  # raises unless 2xx
            for k in range(10):
                vectors = [world.bearings(cells[(k + i) % len(cells)]) for i in range(10)]
                batch = [wire.Observation(robot_id="rest-e2e", bearings=[float(v) for v in b]) for b in vectors]
                acknowledged[site] += http.observe(batch).accepted
    assert acknowledged == dict.fromkeys(SITES, 100)
    models = {site: wait_for(partial(deployment.models, site), f"a model in {site}") for site in SITES}
    state = deployment.inspect("service")["State"]
    restarts = deployment.inspect("service")["RestartCount"]
    t0 = time.monotonic()
    os.kill(int(state["Pid"]), signal.SIGKILL)
    wait_for(
        lambda: deployment.inspect("service")["RestartCount"] > restarts, "the engine restarts the service",
        deadline_s=60, every_s=0.5,
    )  # fmt: skip
    wait_for(deployment.service_healthy, "service healthy after the crash", deadline_s=UP_S, every_s=1.0)
    deployment.timings["crash_to_healthy_s"] = time.monotonic() - t0
    for site in SITES:
        stored = wait_for(partial(deployment.robot, site, "rest-e2e"), f"rest-e2e listed in {site} after the restart")
        assert stored["n_observations"] >= acknowledged[site], site
        after = wait_for(partial(deployment.models, site), f"an active model in {site} after the restart")
        assert models[site]["active"] in {m["version"] for m in after["models"]}, site
