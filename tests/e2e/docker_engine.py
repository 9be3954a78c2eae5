"""A Docker engine of the tests' own, and the images the compose tests run, all from Debian's packages.

* **Engine**: its own ``dockerd`` (never the machine's socket): its own data root, exec root, pid file and
  unix socket in a fresh folder under /tmp, the ``vfs`` storage driver where overlayfs is missing (works on
  any file system), no default bridge, no iptables rules (compose's own bridge network carries the
  containers' traffic; ``docker-proxy`` publishes ports, on 127.0.0.1 only). It is stopped by its pid
  and its folder removed at the end.
* **Base image**: no registry can be reached, so the base is Debian bookworm from its packages
  (``debootstrap --variant=minbase --include=python3,python3-venv``; Python 3.11.2), imported with
  ``docker import``. Its rootfs tarball is cached (see :func:`cache_dir`), keyed by release and package list.
* **Project image**: ``docker/build-image.sh --offline`` (what ``make image-offline`` runs): the host's
  Python 3.11 builds a wheelhouse with ``pip wheel`` (cached, keyed by a hash of pyproject.toml), and the
  image installs from it with ``--no-index``.
* **PostgreSQL image** (for ``docker/compose.replicas.yaml``): ``postgres`` cannot be pulled either, so it is
  another debootstrap'd rootfs, with Debian's ``postgresql-15`` (:data:`PG_IMAGE`), cached the same way.

Everything here skips, saying why, when not root, when dockerd / docker / docker-compose / debootstrap is
missing, when the host Python is not 3.11 (the wheels' ABI), when dockerd does not answer within
:data:`ENGINE_START_S`, or when debootstrap cannot reach a Debian mirror.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from tests.e2e.harness import REPO

RELEASE = "bookworm"
MIRROR = os.environ.get("BEARLOC_DEBIAN_MIRROR", "http://deb.debian.org/debian")
BASE_PACKAGES = ("python3", "python3-venv")
BASE_IMAGE = f"bearloc-base:{RELEASE}"
IMAGE = "bearloc:latest"
#: the PostgreSQL server of the replicas' compose file (stand-in for the postgres image)
PG_PACKAGES = ("postgresql-15",)
PG_IMAGE = f"bearloc-postgres:{RELEASE}"
ENGINE_START_S = 60.0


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


def missing() -> str | None:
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


def run(cmd: list[str], env: dict[str, str] | None = None, timeout: float = 120, **kw: Any) -> str:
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
        return run(["docker", *args], env=self.env, timeout=timeout, **kw)


def _storage_drivers() -> list[str]:
    """``$BEARLOC_DOCKER_STORAGE``, else overlay2 where the kernel has overlayfs, with vfs as the fallback."""
    if env := os.environ.get("BEARLOC_DOCKER_STORAGE"):
        return [env]
    with open("/proc/filesystems") as f:
        overlay = any(line.split()[-1] == "overlay" for line in f if line.strip())
    return ["overlay2", "vfs"] if overlay else ["vfs"]


def start_engine(root: Path) -> Engine:
    """Start dockerd with the first storage driver it accepts; skip when none answers."""
    tails = []
    for driver in _storage_drivers():
        engine = _try_engine(root, driver)
        if isinstance(engine, Engine):
            return engine
        tails.append(f"--- {driver}: {engine}")
        unmount_below(root)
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
    stop_engine(engine)
    return f"exit {proc.poll()}: " + (root / f"dockerd-{driver}.log").read_text(errors="replace")[-1200:]


def stop_engine(engine: Engine) -> None:
    """SIGTERM dockerd by its pid (it stops its containers and its containerd), SIGKILL after 60 s."""
    if engine.proc.poll() is None:
        engine.proc.send_signal(signal.SIGTERM)
        try:
            engine.proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(engine.proc.pid, signal.SIGKILL)
            engine.proc.wait(10)


def unmount_below(root: Path) -> None:
    """Lazily unmount whatever a killed engine may have left mounted under ``root`` (deepest first)."""
    with open("/proc/self/mounts") as f:
        points = [line.split()[1] for line in f]
    for point in sorted((p for p in points if p.startswith(str(root) + "/")), key=len, reverse=True):
        subprocess.run(["umount", "-l", point], capture_output=True)


# -- the images -------------------------------------------------------------------------------------------


def rootfs_tarball(cache: Path, packages: tuple[str, ...] = BASE_PACKAGES) -> Path:
    """A debootstrap'd Debian rootfs with ``packages`` as a tarball, made once per release and package list."""
    key = hashlib.sha256(f"{RELEASE} minbase {' '.join(packages)}".encode()).hexdigest()[:12]
    tarball = cache / f"rootfs-{RELEASE}-{key}.tar"
    if tarball.exists():
        return tarball
    cache.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="rootfs-", dir=cache))
    try:
        cmd = [
            "debootstrap", "--variant=minbase", f"--include={','.join(packages)}",
            RELEASE, str(work / "root"), MIRROR,
        ]  # fmt: skip
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if out.returncode != 0:
            pytest.skip(f"debootstrap {RELEASE} from {MIRROR} failed (no mirror reachable?):\n{out.stdout[-1200:]}")
        root = work / "root"
        for junk in ("var/cache/apt/archives", "var/lib/apt/lists"):
            for p in (root / junk).glob("*"):
                if p.is_file():
                    p.unlink()
        run(["tar", "-C", str(root), "-cf", str(work / "rootfs.tar"), "."], timeout=300)
        os.replace(work / "rootfs.tar", tarball)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return tarball


def import_rootfs(engine: Engine, tarball: Path, image: str) -> None:
    """``docker import`` of a rootfs tarball as ``image`` (a PATH and a shell as its command)."""
    engine.docker(
        "import", "--change", "ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "--change", 'CMD ["/bin/bash"]', str(tarball), image, timeout=300,
    )  # fmt: skip


def build_images(engine: Engine, cache: Path) -> None:
    """The base image (debootstrap) and the project's (``docker/build-image.sh --offline``, its wheelhouse made
    while debootstrap runs)."""
    script = str(REPO / "docker" / "build-image.sh")
    env = {**engine.env, "PYTHON": sys.executable, "BASE_IMAGE": BASE_IMAGE, "IMAGE": IMAGE}
    env["BEARLOC_DOCKER_CACHE"] = str(cache)
    # the wheelhouse (pip wheel, mostly downloads) is made while debootstrap runs, when neither is cached
    wheels = subprocess.Popen(
        ["bash", script, "--wheels"], env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        import_rootfs(engine, rootfs_tarball(cache), BASE_IMAGE)
        out, _ = wheels.communicate(timeout=600)
        assert wheels.returncode == 0, f"build-image.sh --wheels exited {wheels.returncode}\n{out[-3000:]}"
    finally:
        if wheels.poll() is None:  # skipped or failed: pip too, by its process group
            os.killpg(wheels.pid, signal.SIGKILL)
            wheels.wait()
    run(["bash", script, "--offline"], env=env, timeout=600, cwd=REPO)


def build_postgres_image(engine: Engine, cache: Path) -> None:
    """:data:`PG_IMAGE`: Debian's PostgreSQL 15 server on a minbase rootfs (cached like the base's)."""
    import_rootfs(engine, rootfs_tarball(cache, PG_PACKAGES), PG_IMAGE)
