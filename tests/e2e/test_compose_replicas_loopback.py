"""The scaled deployment, ``docker/compose.replicas.yaml``, run with its own commands on loopback.

As :mod:`tests.e2e.test_compose_loopback` does for ``docker/compose.yaml``: the router container is a zenoh
session in router mode loaded from ``docker/zenoh-router.json5`` (its listen endpoint moved to a free loopback
port), and the PostgreSQL container is a fresh database of the tests' throwaway cluster
(:mod:`tests.pg_cluster`).  Both replicas, the trainer and the four robots run the compose file's commands
and environment as subprocesses, the compose hostnames (``router``, ``replica-a``, ``replica-b``) mapped onto
127.0.0.1 and free ports.  Every zenoh session is a client of the router.

What it shows: the two replicas share the two sites (one each), robots of both sites get estimates through
the router whichever replica owns their site, the trainer trains every site through replica a, and the
dashboard stream of every site answers from either replica with that site's robots.
"""

from __future__ import annotations

import signal
import subprocess
from pathlib import Path
from typing import Any

import httpx
import yaml
import zenoh

from client.local import stop_process
from tests.api.conftest import pg_cluster, pg_url  # noqa: F401  (the session's PostgreSQL cluster)
from tests.api.test_dashboard_events import first_state
from tests.e2e.harness import DEADLINE_S, REPO, child_env, free_port, start_service_process, wait_for
from tests.e2e.test_compose_loopback import ROBOTS, SITES, Lines, argv, dockerfile_env, localise

DOCKER = REPO / "docker"
REPLICAS = {"replica-a": "a", "replica-b": "b"}


def services() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load((DOCKER / "compose.replicas.yaml").read_text())
    return doc["services"]


def test_two_replicas_share_the_sites_and_each_shows_every_site(tmp_path: Path, pg_url: str) -> None:  # noqa: F811
    spec = services()
    ports = {"router": free_port(), **{name: free_port() for name in REPLICAS}}
    urls = {name: f"http://127.0.0.1:{ports[name]}" for name in REPLICAS}
    router_cfg = zenoh.Config.from_file(str(DOCKER / "zenoh-router.json5"))
    router_cfg.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{ports["router"]}"]')
    assert spec["replica-a"]["environment"]["BEARLOC_STORE__URL"].startswith("postgresql://")

    replicas: list[subprocess.Popen[bytes]] = []
    procs: list[subprocess.Popen[str]] = []
    outputs: dict[str, Lines] = {}
    with zenoh.open(router_cfg):
        try:
            for name, replica_id in REPLICAS.items():
                env = {**dockerfile_env(), **{k: localise(str(v), ports) for k, v in spec[name]["environment"].items()}}
                assert env["BEARLOC_CLUSTER__REPLICA_ID"] == replica_id
                env.update(BEARLOC_STORE__URL=pg_url, BEARLOC_API__HOST="127.0.0.1", BEARLOC_API__PORT=str(ports[name]))
                cmd = argv(spec[name]["command"], ports)
                replicas.append(start_service_process(cmd, urls[name], child_env(**env), tmp_path / f"{name}.log"))
            for name in ("trainer", *ROBOTS):
                proc = subprocess.Popen(
                    argv(spec[name]["command"], ports),
                    env=child_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                )  # fmt: skip
                procs.append(proc)
                outputs[name] = Lines(proc)

            def shared() -> dict[str, str] | None:  # each site live on one replica; both replicas own one
                owners = {}
                for url in urls.values():
                    listed = {s["id"]: s for s in httpx.get(f"{url}/sites", timeout=10).json()["sites"]}
                    owners = {site: listed[site]["owner"] for site in SITES if listed[site]["alive"]}
                    if len(owners) != len(SITES) or set(owners.values()) != set(REPLICAS.values()):
                        return None
                return owners

            wait_for(shared, "both sites owned, one by each replica, as both replicas list them", deadline_s=60)

            def localizers_got_estimates() -> bool:
                for name, (_, _, role) in ROBOTS.items():
                    status = outputs[name].robot_status()
                    if role == "localize" and not (status and int(status["est"]) > 0 and status["model"] != "-"):
                        return False
                return True

            try:
                wait_for(localizers_got_estimates, "estimates reach both localizing robots", deadline_s=150)
            except AssertionError as e:
                tails = "\n".join(f"--- {n}\n" + "\n".join(o.lines[-15:]) for n, o in outputs.items())
                raise AssertionError(f"{e}\n{tails}") from None
            for site in SITES:
                robot_ids = {robot_id for s, robot_id, _ in ROBOTS.values() if s == site}
                for name, url in urls.items():
                    with httpx.Client(base_url=url, timeout=30) as c:

                        def shows(
                            site: str = site, c: httpx.Client = c, want: set[str] = robot_ids
                        ) -> dict[str, Any] | None:
                            doc = first_state(c, f"/sites/{site}/events")
                            return doc if want <= {r["robot_id"] for r in doc["robots"]} else None

                        doc = wait_for(shows, f"{name}'s dashboard stream of {site} shows {sorted(robot_ids)}")
                        assert doc["site"] == site and doc["model"] is not None, (name, site)
        finally:
            codes = [stop_process(p, DEADLINE_S, sig=signal.SIGINT) for p in procs]
            replica_codes = [stop_process(p, DEADLINE_S) for p in replicas]
    assert codes == [0] * len(procs), "\n".join(f"--- {n}\n" + "\n".join(o.lines[-20:]) for n, o in outputs.items())
    assert all(code in (0, -signal.SIGTERM) for code in replica_codes), replica_codes
    for name in REPLICAS:
        assert "Traceback" not in (tmp_path / f"{name}.log").read_text(), name
