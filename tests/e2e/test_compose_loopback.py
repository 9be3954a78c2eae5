"""End to end through a zenoh router: the compose deployment's own commands, on loopback.

The router container is stood in for by a zenoh session in router mode loaded
from ``docker/zenoh-router.json5`` (only its listen endpoint moved to a free
loopback port).  The service, trainer and robot commands are read from
``docker/compose.yaml`` and run as subprocesses with the compose hostnames
(``router``, ``service``) replaced by 127.0.0.1 and free ports, and ``/data``
by a temporary folder (the lab's site document stays where compose mounts it
from, ``docker/sites/``).  Every zenoh session is a *client* of the router, as in
compose, so the only way an estimate can reach a robot is through the router.
Both sites run: the paper's room (r1 surveys, r2 localizes) and the lab (r3, r4).
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import yaml
import zenoh

from client.http import HttpClient
from client.local import stop_process
from client.zenoh_client import ZenohClient
from service.core.world import paper_world
from tests.e2e.harness import DEADLINE_S, REPO, child_env, free_port, start_service_process, wait_for

DOCKER = REPO / "docker"
#: the compose services of the robots: (site, robot id, role)
ROBOTS = {
    "robot-survey": ("paper", "r1", "survey"),
    "robot-localize": ("paper", "r2", "localize"),
    "robot-lab-survey": ("lab", "r3", "survey"),
    "robot-lab-localize": ("lab", "r4", "localize"),
}
SITES = ("paper", "lab")
#: where compose mounts docker/sites/ in the service container
SITES_MOUNT = "/etc/bearloc/sites/"
ROBOT_LINE = re.compile(
    # a status line may end in a warning after the model (e.g. "WARNING model v5 leaves 7 cells uncovered ...")
    r"^(?P<id>\S+) \[(?P<role>\w+)\] sent (?P<sent>\d+) estimates (?P<est>\d+) .*? model (?P<model>\S+)"
    r"(?: WARNING .*)?$"
)


def compose() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load((DOCKER / "compose.yaml").read_text())
    return doc["services"]


def dockerfile_env() -> dict[str, str]:
    """The ``ENV`` defaults the image sets (``ENV A=1 \\ B=2`` form)."""
    text = (DOCKER / "Dockerfile").read_text().replace("\\\n", " ")
    env: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("ENV "):
            env.update(dict(item.split("=", 1) for item in line[4:].split()))
    # the image's venv (PATH=/opt/bearloc/bin:$PATH) means nothing here: this test runs sys.executable
    return {k: v for k, v in env.items() if k not in ("PATH", "VIRTUAL_ENV")}


def localise(value: str, ports: dict[str, int], data: Path | None = None) -> str:
    """A compose value with the container names mapped onto loopback: ``ports`` by compose host name (``router``
    listens on 7447 in compose, every other on 8000), the sites' mount onto docker/sites/, and ``/data`` onto
    ``data`` where given."""
    for host, port in ports.items():
        value = value.replace(f"{host}:{7447 if host == 'router' else 8000}", f"127.0.0.1:{port}")
    value = value.replace(SITES_MOUNT, f"{DOCKER / 'sites'}/")
    return value if data is None else value.replace("/data/", f"{data}/")


def argv(command: list[str], ports: dict[str, int], data: Path | None = None) -> list[str]:
    """The container command as a local argv (``bearloc`` -> ``python -m service.cli``)."""
    head = {"bearloc": [sys.executable, "-m", "service.cli"], "python": [sys.executable]}[command[0]]
    return head + [localise(str(a), ports, data) for a in command[1:]]


class Lines:
    """Collects a subprocess's stdout lines in a thread."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            self.lines.append(line.rstrip())

    def robot_status(self) -> dict[str, str] | None:
        for line in reversed(self.lines):
            m = ROBOT_LINE.match(line)
            if m:
                return m.groupdict()
        return None


def test_estimates_flow_from_robots_through_the_router_to_the_service_and_back(tmp_path: Path) -> None:
    services = compose()
    ports = {"router": free_port(), "service": free_port()}
    router_cfg = zenoh.Config.from_file(str(DOCKER / "zenoh-router.json5"))
    router_cfg.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{ports["router"]}"]')

    service_env = {**dockerfile_env(), **{k: str(v) for k, v in services["service"]["environment"].items()}}
    service_env = {k: localise(v, ports, tmp_path) for k, v in service_env.items()}
    service_env["BEARLOC_API__HOST"] = "127.0.0.1"  # 0.0.0.0 in the container; loopback here
    service_env["BEARLOC_API__PORT"] = str(ports["service"])
    url = f"http://127.0.0.1:{ports['service']}"

    procs: list[subprocess.Popen[str]] = []
    with zenoh.open(router_cfg):
        service = start_service_process(
            argv(services["service"]["command"], ports, tmp_path), url, child_env(**service_env), tmp_path / "svc.log"
        )
        try:
            outputs: dict[str, Lines] = {}
            for name in ("trainer", *ROBOTS):
                proc = subprocess.Popen(
                    argv(services[name]["command"], ports, tmp_path),
                    env=child_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                )  # fmt: skip
                procs.append(proc)
                outputs[name] = Lines(proc)

            def localizers_got_estimates() -> dict[str, dict[str, str] | None] | None:
                out = {}
                for name, (_, _, role) in ROBOTS.items():
                    status = outputs[name].robot_status()
                    if role == "localize" and not (status and int(status["est"]) > 0 and status["model"] != "-"):
                        return None
                    out[name] = status
                return out

            statuses = wait_for(localizers_got_estimates, "estimates reach both localizing robots", deadline_s=150)
            for name, (_, robot_id, role) in ROBOTS.items():
                status = statuses[name]
                assert status is not None and status["id"] == robot_id and status["role"] == role, (name, status)
                assert int(status["sent"]) > 0

            for site in SITES:
                with HttpClient(url, site=site) as http:
                    robots = {r.robot_id: r for r in http.robots().robots}
                    for robot_id in (r for s, r, _ in ROBOTS.values() if s == site):
                        assert robots[robot_id].alive, (site, robot_id)  # liveliness tokens seen through the router
                    assert http.models().active is not None, site
            # a query through the router gets the same answer as over HTTP
            world = paper_world()
            bearings = [float(v) for v in world.bearings(world.cell_centres()[6])]
            with ZenohClient([f"tcp/127.0.0.1:{ports['router']}"], mode="client") as zc, HttpClient(url) as http:
                assert zc.localize(bearings) == http.localize(bearings)
        finally:
            codes = [stop_process(p, DEADLINE_S, sig=signal.SIGINT) for p in procs]
            service_code = stop_process(service, DEADLINE_S)
    assert codes == [0] * len(procs), "\n".join(f"--- {n}\n" + "\n".join(o.lines[-20:]) for n, o in outputs.items())
    # uvicorn shuts down gracefully on SIGTERM, then re-raises the signal, so a clean stop reads -SIGTERM
    assert service_code in (0, -signal.SIGTERM)
    assert "Traceback" not in (tmp_path / "svc.log").read_text()
