"""A full disk: a clear error, readiness false, nothing corrupt, then recovery (read-only: test_read_only_store.py).

The service runs as its own process inside a private mount namespace
(``unshare -m``) whose data folder is a small tmpfs, so the test can really fill
the disk.  The test enters that namespace with
``nsenter`` to fill/free the disk, to remount, and to run
``PRAGMA integrity_check`` on the file.  Skipped (with the reason) where the
machine does not allow mount namespaces.
"""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from tests.api.servers import REPO, free_port, survey, wait_healthy

TMPFS_SIZE = "8m"


def _namespaces_work() -> str | None:
    """``None`` when ``unshare -m`` + a tmpfs mount work here, else why not."""
    if not (shutil.which("unshare") and shutil.which("nsenter")):
        return "unshare/nsenter not installed"
    probe = subprocess.run(
        ["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt && mount -o remount,ro /mnt"],
        capture_output=True,
        text=True,
    )
    return None if probe.returncode == 0 else f"no mount namespace here: {probe.stderr.strip()}"


WHY_NOT = _namespaces_work()
pytestmark = pytest.mark.skipif(WHY_NOT is not None, reason=str(WHY_NOT))


def _sql(database: str, statement: str) -> str:
    """A shell command printing the one value ``statement`` returns on ``database`` (a path or a file: URI)."""
    code = f"import sqlite3; print(sqlite3.connect({database!r}, uri=True).execute({statement!r}).fetchone()[0])"
    return f"{sys.executable} -c {shlex.quote(code)}"


class MountedService:
    """``python -m service`` with its SQLite file on a private tmpfs of ``TMPFS_SIZE``."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.db = folder / "bearloc.db"
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        service = f"{sys.executable} -m service --host 127.0.0.1 --port {self.port} --db {self.db}"
        script = f"mount -t tmpfs -o size={TMPFS_SIZE} tmpfs {folder} && exec {service}"
        env = {**os.environ, "BEARLOC_ZENOH__ENABLED": "false", "BEARLOC_LOG_LEVEL": "warning", "PYTHONPATH": str(REPO)}
        self.proc = subprocess.Popen(["unshare", "-m", "sh", "-c", script], env=env, cwd=REPO, stderr=subprocess.PIPE)
        wait_healthy(self.base_url, proc=self.proc)

    def inside(self, command: str) -> subprocess.CompletedProcess[str]:
        """Run a shell command in the service's mount namespace (where the tmpfs is)."""
        return subprocess.run(
            ["nsenter", "-t", str(self.proc.pid), "-m", "sh", "-c", command], capture_output=True, text=True
        )

    def integrity(self) -> str:
        """``PRAGMA integrity_check`` of the service's file, run from a separate process."""
        return self.inside(_sql(str(self.db), "PRAGMA integrity_check")).stdout.strip()

    def stop(self) -> str:
        """SIGTERM, wait; what the service wrote to stderr."""
        self.proc.terminate()
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        return err.decode(errors="replace")


@pytest.fixture
def mounted(tmp_path: Path) -> Iterator[MountedService]:
    svc = MountedService(tmp_path / "data")
    yield svc
    svc.stop()


def _post(c: httpx.Client, batch: list[dict[str, object]]) -> httpx.Response:
    return c.post("/observations", json={"observations": batch})


def _assert_clear_store_error(r: httpx.Response) -> None:
    assert r.status_code == 503, r.text
    item = r.json()["detail"][0]
    assert item["type"] == "store_unavailable"
    assert "store" in item["msg"]


def test_full_disk_gives_a_clear_error_readiness_false_and_nothing_corrupt(mounted: MountedService) -> None:
    acked: list[dict[str, object]] = []
    with httpx.Client(base_url=mounted.base_url, timeout=30) as c:
        first = survey(5, seed=1, robot="before")
        assert _post(c, first).status_code == 202
        acked += first
        mounted.inside(f"dd if=/dev/zero of={mounted.folder}/filler bs=64k 2>/dev/null; true")
        refused = None
        for k in range(60):  # until the store cannot take more (the WAL may still have room for a few)
            batch = survey(20, seed=100 + k, robot="during")
            r = _post(c, batch)
            if r.status_code == 202:
                acked += batch
                continue
            refused = r
            break
        assert refused is not None, "the disk never filled"
        _assert_clear_store_error(refused)
        ready = c.get("/readyz")
        assert ready.status_code == 503 and "store" in ready.json()["error"]
        assert c.get("/healthz").status_code == 200  # alive, just not ready
        assert mounted.integrity() == "ok"

        mounted.inside(f"rm -f {mounted.folder}/filler")
        assert c.get("/readyz").status_code == 200
        after = survey(2, seed=7, robot="after")
        assert _post(c, after).status_code == 202
        acked += after
        stored = {
            (o["robot_id"], o["t"]) for o in c.get("/observations", params={"limit": 10_000}).json()["observations"]
        }
    assert {(o["robot_id"], o["t"]) for o in acked} <= stored
    assert mounted.integrity() == "ok"
