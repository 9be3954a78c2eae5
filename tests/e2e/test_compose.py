"""The docker deployment: ``docker-compose config`` validation and the files it names.

No Docker engine runs here; :mod:`tests.e2e.test_compose_loopback` runs the
containers' commands on loopback, and :mod:`tests.e2e.test_compose_docker` runs
the compose file in a Docker engine of its own.  The config test needs Debian's
``docker-compose`` binary (``.ci/system-deps`` installs it) and skips, saying
so, when it is absent.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
import zenoh

from tests.e2e.harness import REPO

DOCKER = REPO / "docker"


@pytest.mark.skipif(
    shutil.which("docker-compose") is None,
    reason="docker-compose binary not installed (apt-get install docker-compose)",
)
def test_docker_compose_config_accepts_the_file() -> None:
    out = subprocess.run(
        ["docker-compose", "-f", str(DOCKER / "compose.yaml"), "config"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    resolved = yaml.safe_load(out.stdout)
    services = resolved["services"]
    assert set(services) == {
        "router", "service", "trainer", "robot-survey", "robot-localize", "robot-lab-survey", "robot-lab-localize",
    }  # fmt: skip
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    assert services["service"]["build"]["dockerfile"] == "docker/Dockerfile"
    # long syntax ({target: 8000, ...}), or "HOST_IP:PUBLISHED:TARGET/tcp" with a host ip (BEARLOC_BIND)
    targets = [
        int(p["target"]) if isinstance(p, dict) else int(p.split(":")[-1].split("/")[0])
        for p in services["service"]["ports"]
    ]
    assert 8000 in targets
    assert any(v["target"] == "/data" and v["type"] == "volume" for v in _volumes(services["service"]))
    for name in ("robot-survey", "robot-localize", "robot-lab-survey", "robot-lab-localize"):
        command = services[name]["command"]
        assert command[command.index("--connect") + 1] == "tcp/router:7447"
    assert services["service"]["environment"]["BEARLOC_ZENOH__CONNECT"] == '["tcp/router:7447"]'
    # the lab: its document mounted into the service (docker/sites/), served by BEARLOC_SITES
    mount = next(v for v in _volumes(services["service"]) if v["target"] == "/etc/bearloc/sites")
    assert mount["type"] == "bind" and Path(mount["source"]).resolve() == (DOCKER / "sites").resolve()
    assert json.loads(services["service"]["environment"]["BEARLOC_SITES"]) == ["/etc/bearloc/sites/lab.json"]
    for name, role in (("robot-lab-survey", "survey"), ("robot-lab-localize", "localize")):
        command = services[name]["command"]
        assert (
            command[command.index("--site") + 1] == "lab"
            and command[command.index("--url") + 1] == "http://service:8000"
        )
        assert ("--survey" in command) == (role == "survey")
        # the robot takes the site's document from the service, so it starts once the service is healthy
        assert services[name]["depends_on"]["service"]["condition"] == "service_healthy"


def test_the_compose_lab_site_is_the_shipped_lab() -> None:
    """docker/sites/lab.json, mounted into the service, is a copy of the package's lab: they must not drift."""
    mounted = json.loads((DOCKER / "sites" / "lab.json").read_text())
    shipped = json.loads((REPO / "service" / "core" / "sites" / "lab.json").read_text())
    assert mounted == shipped
    assert mounted["id"] == "lab"


def _volumes(service: dict[str, object]) -> list[dict[str, str]]:
    out = []
    for v in service.get("volumes", []):  # type: ignore[attr-defined]
        if isinstance(v, str):  # short syntax "source:target[:mode]"
            source, target = v.split(":")[:2]
            out.append(
                {"source": source, "target": target, "type": "bind" if source.startswith((".", "/")) else "volume"}
            )
        else:
            out.append(v)
    return out


def test_router_config_is_a_valid_zenoh_router_config_without_multicast() -> None:
    cfg = zenoh.Config.from_file(str(DOCKER / "zenoh-router.json5"))
    assert cfg.get_json("mode") == '"router"'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("listen/endpoints") == '["tcp/0.0.0.0:7447"]'


def test_image_is_slim_by_default_non_root_and_the_health_check_is_the_services_alone() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    lines = [line.strip() for line in text.splitlines()]
    base = next(line.split("=", 1)[1] for line in lines if line.startswith("ARG BASE_IMAGE="))
    assert base.startswith("python:3.11") and base.endswith("-slim")
    assert [line for line in lines if line.startswith("FROM ")] == ["FROM ${BASE_IMAGE}"]
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    # an image HEALTHCHECK would be inherited by the robots' and the trainer's containers too
    assert not any(line.startswith("HEALTHCHECK") for line in lines)
    services = yaml.safe_load((DOCKER / "compose.yaml").read_text())["services"]
    check = services["service"]["healthcheck"]
    assert check["test"][0] == "CMD" and any("/healthz" in part for part in check["test"])
    assert [name for name, s in services.items() if "healthcheck" in s] == ["service"]
    # every service of the bearloc image builds it or never pulls it (Compose v2 would try a registry)
    for name, s in services.items():
        if s["image"].startswith("bearloc:"):
            assert "build" in s or s.get("pull_policy") == "never", name


def test_the_image_build_compiles_the_kernels_into_the_cache_the_service_then_loads(tmp_path: Path) -> None:
    """The Dockerfile's compile step, run here with its ``NUMBA_CACHE_DIR``; a second process loads, not compiles."""
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    env_line = next(line for line in text.splitlines() if line.startswith("ENV NUMBA_CACHE_DIR="))
    assert env_line.split("=", 1)[1].strip().startswith("/var/cache/")
    compile_step = next(line for line in text.splitlines() if "import service.core.chart_kernel" in line)
    code = compile_step.split('python -c "', 1)[1].split('"', 1)[0]
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, check=True, timeout=300)
    assert any(tmp_path.rglob("*chart_kernel*.nbi")), "the build step wrote no numba cache"
    probe = (
        "from service.core import chart_kernel as k\n"
        "for f in (k.locate_rows,):\n"
        "    print(sum(f.stats.cache_hits.values()), sum(f.stats.cache_misses.values()))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], env=env, cwd=REPO, check=True, timeout=300, capture_output=True, text=True
    )
    hits_misses = [tuple(map(int, line.split())) for line in out.stdout.splitlines()]
    assert hits_misses == [(1, 0)], out.stdout  # every signature loaded from the cache, none compiled


@pytest.mark.skipif(
    shutil.which("docker-compose") is None,
    reason="docker-compose binary not installed (apt-get install docker-compose)",
)
def test_docker_compose_config_accepts_the_replicas_file() -> None:
    """The scaled file: PostgreSQL, the router, two replicas with distinct ids on one database (one builds the
    image, the other runs it), each published on its own host port; everything that uses the image builds it or
    says ``pull_policy: never``."""
    out = subprocess.run(
        ["docker-compose", "-f", str(DOCKER / "compose.replicas.yaml"), "config"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    services = yaml.safe_load(out.stdout)["services"]
    assert {"router", "postgres", "replica-a", "replica-b", "trainer"} <= set(services)
    envs = [services[name]["environment"] for name in ("replica-a", "replica-b")]
    assert [e["BEARLOC_CLUSTER__REPLICA_ID"] for e in envs] == ["a", "b"]
    assert envs[0]["BEARLOC_STORE__URL"] == envs[1]["BEARLOC_STORE__URL"]
    assert (
        envs[0]["BEARLOC_STORE__URL"].startswith("postgresql://bearloc:")
        and "@postgres:5432/" in envs[0]["BEARLOC_STORE__URL"]
    )
    for e in envs:
        assert e["BEARLOC_ZENOH__CONNECT"] == '["tcp/router:7447"]' and e["BEARLOC_ZENOH__MODE"] == "client"
        assert json.loads(e["BEARLOC_SITES"]) == ["/etc/bearloc/sites/lab.json"]
    published = [str(p["published"]) if isinstance(p, dict) else p.split(":")[-2] for n in ("replica-a", "replica-b")
                 for p in services[n]["ports"]]  # fmt: skip
    assert published == ["8000", "8001"]
    for name, svc in services.items():
        if svc.get("image") == "bearloc:latest":
            assert "build" in svc or svc.get("pull_policy") == "never", name
    assert services["replica-a"]["depends_on"]["postgres"]["condition"] == "service_healthy"
