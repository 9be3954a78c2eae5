"""The compose demo, run for real: ``docker/compose.yaml`` in a Docker engine this test starts itself.

* **Engine**: its own ``dockerd`` (never the machine's socket): its own data root, exec root, pid file and
  unix socket in a fresh folder under /tmp, the ``vfs`` storage driver (works on any file system, no
  overlay mounts), no default bridge, no iptables rules (compose's own bridge network carries the
  containers' traffic; ``docker-proxy`` publishes ports, on 127.0.0.1 only). It is stopped by its pid
  and its folder removed at the end.
* **Base image**: no registry can be reached, so the base is Debian bookworm from its packages
  (``debootstrap --variant=minbase --include=python3,python3-venv``; Python 3.11.2), imported with
  ``docker import``. Its rootfs tarball is cached (see :func:`cache_dir`), keyed by release and package list.
* **Project image**: ``docker/build-image.sh --offline`` (what ``make image-offline`` runs): the host's
  Python 3.11 builds a wheelhouse with ``pip wheel`` (cached, keyed by a hash of pyproject.toml), and the
  image installs from it with ``--no-index``.
* **Router**: ``eclipse/zenoh`` cannot be pulled either; ``tests/e2e/compose.router-standin.yaml``
  replaces only that service by the project image running a zenoh session in router mode from
  ``docker/zenoh-router.json5``.

Then ``docker-compose -f docker/compose.yaml -f <stand-in> -p <unique> up -d`` (Debian's docker-compose)
and the checks, in order (each test also waits for what it needs, so one can run alone), every one for both
sites the compose file runs (the paper's room and the lab, its document mounted from ``docker/sites/``). Skips, saying
why, when not root, when dockerd / docker / docker-compose / debootstrap is missing, when the host Python
is not 3.11 (the wheels' ABI), when dockerd does not answer within ``ENGINE_START_S``, or when debootstrap
cannot reach a Debian mirror. Measured on 2 shared cores (docs/docker.md): warm (rootfs and wheelhouse
cached) 1 min 47 s on a quiet machine, 6 min under a load average of 12-17; cold 8.5-9 min under load.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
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
from tests.e2e.harness import REPO, wait_for
from tests.e2e.test_compose_loopback import ROBOT_LINE, ROBOTS, SITES

pytestmark = [pytest.mark.timeout(900)]

RELEASE = "bookworm"
MIRROR = os.environ.get("BEARLOC_DEBIAN_MIRROR", "http://deb.debian.org/debian")
BASE_PACKAGES = ("python3", "python3-venv")
BASE_IMAGE = f"bearloc-base:{RELEASE}"
IMAGE = "bearloc:latest"
STANDIN = REPO / "tests" / "e2e" / "compose.router-standin.yaml"
ENGINE_START_S = 60.0
#: the lab's data, beside the main store (/data/bearloc.db) on the same volume (service/sites.py)
LAB_DB = "/data/bearloc.sites/lab.db"
UP_S = 240.0  # first health: the service's start (numba kernels load from the image's cache) on a busy VM


def cache_dir() -> Path:
    """Where the base rootfs tarball and the wheelhouse are kept between runs.

    ``$BEARLOC_DOCKER_CACHE``, else /var/cache/bearloc-docker (root), else
    ``${XDG_CACHE_HOME:-~/.cache}/bearloc-docker``.
    """
    if env := os.environ.get("BEARLOC_DOCKER_CACHE"):
        return Path(env)
    system = Path("/var/cache/bearloc-docker")
    with contextlib.suppress(OSError):
        system.mkdir(parents=True, exist_ok=True)
        if os.access(system, os.W_OK):
            return system
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "bearloc-docker"


def _missing() -> str | None:
    if os.geteuid() != 0:
        return "needs root to start its own dockerd"
    for tool, pkg in (
        ("dockerd", "docker.io"), ("docker", "docker.io"), ("docker-compose", "docker-compose"),
        ("debootstrap", "debootstrap"),
    ):  # fmt: skip
        if shutil.which(tool) is None:
            return f"no {tool} binary (apt-get install {pkg}; .ci/system-deps does)"
    if sys.version_info[:2] != (3, 11):
        return f"the wheelhouse is built by this Python ({sys.version.split()[0]}), and the image's is 3.11"
    return None


def _run(cmd: list[str], env: dict[str, str] | None = None, timeout: float = 120, **kw: Any) -> str:
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, **kw)
    if out.returncode != 0:
        raise AssertionError(
            f"{' '.join(cmd[:4])}... exited {out.returncode}\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
        )
    return out.stdout


# -- the engine -------------------------------------------------------------------------------------------


@dataclass
class Engine:
    """A dockerd of this test's own, reached through ``env`` (DOCKER_HOST)."""

    root: Path
    proc: subprocess.Popen[bytes]
    env: dict[str, str]

    def docker(self, *args: str, timeout: float = 120, **kw: Any) -> str:
        return _run(["docker", *args], env=self.env, timeout=timeout, **kw)


def _storage_drivers() -> list[str]:
    """``$BEARLOC_DOCKER_STORAGE``, else overlay2 where the kernel has overlayfs, with vfs as the fallback."""
    if env := os.environ.get("BEARLOC_DOCKER_STORAGE"):
        return [env]
    with open("/proc/filesystems") as f:
        overlay = any(line.split()[-1] == "overlay" for line in f if line.strip())
    return ["overlay2", "vfs"] if overlay else ["vfs"]


def _start_engine(root: Path) -> Engine:
    """Start dockerd with the first storage driver it accepts; skip when none answers."""
    tails = []
    for driver in _storage_drivers():
        engine = _try_engine(root, driver)
        if isinstance(engine, Engine):
            return engine
        tails.append(f"--- {driver}: {engine}")
        _unmount_below(root)
        shutil.rmtree(root / "data", ignore_errors=True)
        shutil.rmtree(root / "exec", ignore_errors=True)
    pytest.skip(f"dockerd did not start within {ENGINE_START_S:.0f} s:\n" + "\n".join(tails))


def _try_engine(root: Path, driver: str) -> Engine | str:
    sock = root / "docker.sock"
    log = open(root / f"dockerd-{driver}.log", "wb")  # noqa: SIM115 (kept open for dockerd's lifetime)
    ns = f"bearloc-e2e-{os.getpid()}"
    cmd = [
        "dockerd",
        "--data-root", str(root / "data"), "--exec-root", str(root / "exec"), "--pidfile", str(root / "dockerd.pid"),
        "-H", f"unix://{sock}", "--storage-driver", driver,
        "--bridge", "none", "--iptables=false", "--ip-masq=false", "--ip", "127.0.0.1",
        "--default-address-pool", f"base=10.{200 + os.getpid() % 50}.0.0/16,size=24",  # apart from a run beside
        "--containerd-namespace", ns, "--containerd-plugins-namespace", f"{ns}-plugins",
        "--log-level", "warn",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    env = {**os.environ, "DOCKER_HOST": f"unix://{sock}", "DOCKER_BUILDKIT": "0", "COMPOSE_DOCKER_CLI_BUILD": "0"}
    env["BEARLOC_BIND"] = "127.0.0.1"  # compose publishes the ports on loopback only
    engine = Engine(root, proc, env)
    end = time.monotonic() + ENGINE_START_S
    while time.monotonic() < end and proc.poll() is None:
        if subprocess.run(["docker", "info"], env=env, capture_output=True, timeout=30).returncode == 0:
            return engine
        time.sleep(0.5)
    _stop_engine(engine)
    return f"exit {proc.poll()}: " + (root / f"dockerd-{driver}.log").read_text(errors="replace")[-1200:]


def _stop_engine(engine: Engine) -> None:
    """SIGTERM dockerd by its pid (it stops its containers and its containerd), SIGKILL after 60 s."""
    if engine.proc.poll() is None:
        engine.proc.send_signal(signal.SIGTERM)
        try:
            engine.proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(engine.proc.pid, signal.SIGKILL)
            engine.proc.wait(10)


def _unmount_below(root: Path) -> None:
    """Lazily unmount whatever a killed engine may have left mounted under ``root`` (deepest first)."""
    with open("/proc/self/mounts") as f:
        points = [line.split()[1] for line in f]
    for point in sorted((p for p in points if p.startswith(str(root) + "/")), key=len, reverse=True):
        subprocess.run(["umount", "-l", point], capture_output=True)


# -- the images -------------------------------------------------------------------------------------------


def _base_tarball(cache: Path) -> Path:
    """The debootstrap'd rootfs as a tarball, made once per release and package list."""
    key = hashlib.sha256(f"{RELEASE} minbase {' '.join(BASE_PACKAGES)}".encode()).hexdigest()[:12]
    tarball = cache / f"rootfs-{RELEASE}-{key}.tar"
    if tarball.exists():
        return tarball
    cache.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="rootfs-", dir=cache))
    try:
        cmd = [
            "debootstrap", "--variant=minbase", f"--include={','.join(BASE_PACKAGES)}",
            RELEASE, str(work / "root"), MIRROR,
        ]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=480)
        if out.returncode != 0:
            pytest.skip(f"debootstrap {RELEASE} from {MIRROR} failed (no mirror reachable?):\n{out.stdout[-1200:]}")
        root = work / "root"
        for junk in ("var/cache/apt/archives", "var/lib/apt/lists"):
            for p in (root / junk).glob("*"):
                if p.is_file():
                    p.unlink()
        _run(["tar", "-C", str(root), "-cf", str(work / "rootfs.tar"), "."], timeout=300)
        os.replace(work / "rootfs.tar", tarball)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return tarball


def _build_images(engine: Engine, cache: Path) -> None:
    script = str(REPO / "docker" / "build-image.sh")
    env = {**engine.env, "PYTHON": sys.executable, "BASE_IMAGE": BASE_IMAGE, "IMAGE": IMAGE}
    env["BEARLOC_DOCKER_CACHE"] = str(cache)
    # the wheelhouse (pip wheel, mostly downloads) is made while debootstrap runs, when neither is cached
    wheels = subprocess.Popen(
        ["bash", script, "--wheels"], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        tarball = _base_tarball(cache)
        engine.docker(
            "import", "--change", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
            "--change", 'CMD ["/bin/bash"]', str(tarball), BASE_IMAGE, timeout=300,
        )  # fmt: skip
        out, _ = wheels.communicate(timeout=600)
        assert wheels.returncode == 0, f"build-image.sh --wheels exited {wheels.returncode}\n{out[-3000:]}"
    finally:
        if wheels.poll() is None:  # skipped or failed: pip too, by its process group
            os.killpg(wheels.pid, signal.SIGKILL)
            wheels.wait()
    _run(["bash", script, "--offline"], env=env, timeout=600, cwd=REPO)


# -- the deployment ---------------------------------------------------------------------------------------


@dataclass
class Deployment:
    engine: Engine
    project: str
    http_port: int
    env: dict[str, str]
    timings: dict[str, float] = field(default_factory=dict)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    def compose(self, *args: str, timeout: float = 240) -> str:
        files = ["-f", str(REPO / "docker" / "compose.yaml"), "-f", str(STANDIN)]
        return _run(["docker-compose", "-p", self.project, *files, *args], env=self.env, timeout=timeout, cwd=REPO)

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


@pytest.fixture(scope="module")
def deployment() -> Iterator[Deployment]:
    if why := _missing():
        pytest.skip(why)
    t0 = time.monotonic()
    cache = cache_dir()
    root = Path(tempfile.mkdtemp(prefix="bld-", dir="/tmp"))  # short: unix socket paths live under it
    engine: Engine | None = None
    dep: Deployment | None = None
    try:
        engine = _start_engine(root)
        ports = {"BEARLOC_HTTP_PORT": str(free_port()), "BEARLOC_ZENOH_PORT": str(free_port())}
        dep = Deployment(engine, f"bearloce2e{os.getpid()}", int(ports["BEARLOC_HTTP_PORT"]), {**engine.env, **ports})
        _build_images(engine, cache)
        dep.timings["images_s"] = time.monotonic() - t0
        dep.compose("up", "-d")
        wait_for(dep.service_healthy, "the service container reports healthy", deadline_s=UP_S, every_s=1.0)
        dep.timings["healthy_s"] = time.monotonic() - t0
        yield dep
    finally:
        try:
            if dep is not None and engine is not None and engine.proc.poll() is None:
                with contextlib.suppress(AssertionError, subprocess.TimeoutExpired):
                    dep.compose("down", "-v", "--timeout", "5", timeout=120)
        finally:
            if engine is not None:
                _stop_engine(engine)
            _unmount_below(root)
            shutil.rmtree(root, ignore_errors=True)
            timings = dep.timings if dep is not None else {}
            print(f"\ncompose-in-docker timings: {timings}, total {time.monotonic() - t0:.0f} s")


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
