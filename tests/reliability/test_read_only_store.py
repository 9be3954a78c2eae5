"""A read-only store: reads keep being served, writes are refused, readiness false, the file untouched, then recovery.

Two real read-only conditions (root ignores permission bits, so ``chmod`` would prove nothing):

* at start: the data folder is a tmpfs in a private mount namespace
  (``unshare -m``, kept alive by a sleeping process), remounted read-only
  between two runs of ``python -m service``; the test enters the namespace with
  ``nsenter`` to remount, hash and check the file.  A mid-run remount is not
  possible (the kernel refuses ``remount,ro`` with ``EBUSY`` while SQLite holds
  the file open for writing), hence:
* mid-run: ``chattr +i`` on the database file, its ``-wal`` and its folder
  while the service runs (ext4 refuses writes through already open
  descriptors of an immutable file).  The ``-shm`` file is left alone: SQLite
  writes it through ``mmap``, and a write fault on an immutable mapping is a
  ``SIGBUS`` that kills the process; it is shared memory, not data.

Each test is skipped, with the reason, where its condition cannot be made.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh

from service import wire
from tests.api.servers import REPO, ProcessServer, free_port, survey, wait_healthy
from tests.reliability.test_disk_faults import TMPFS_SIZE, WHY_NOT, _sql
from tests.zenoh.conftest import connect, recv, wait_for

#: no background retrain: the test decides which versions exist
NO_RETRAIN = {"BEARLOC_GRAPH__REBUILD_EVERY": str(10**9)}
ROBOT = "ro-robot"


class PrivateTmpfs:
    """A tmpfs at ``folder`` inside a private mount namespace, alive while a sleeping process holds it."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        script = f"mount -t tmpfs -o size={TMPFS_SIZE} tmpfs {folder} && echo mounted && exec sleep 600"
        self.holder = subprocess.Popen(["unshare", "-m", "sh", "-c", script], stdout=subprocess.PIPE, text=True)
        assert self.holder.stdout is not None and self.holder.stdout.readline().strip() == "mounted"

    def inside(self, command: str) -> subprocess.CompletedProcess[str]:
        """Run a shell command in the namespace (where the tmpfs is); fails the test when it fails."""
        done = subprocess.run(
            ["nsenter", "-t", str(self.holder.pid), "-m", "sh", "-c", command], capture_output=True, text=True
        )
        assert done.returncode == 0, f"{command}: {done.stderr}"
        return done

    def serve(self, db: Path, env: dict[str, str]) -> tuple[subprocess.Popen[bytes], str]:
        """``python -m service`` on ``db`` inside the namespace; the process and its base URL once healthy."""
        port = free_port()
        cmd = [sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port), "--db", str(db)]
        full_env = {**os.environ, "BEARLOC_LOG_LEVEL": "warning", "PYTHONPATH": str(REPO), **env}
        proc = subprocess.Popen(
            ["nsenter", "-t", str(self.holder.pid), "-m", *cmd], env=full_env, cwd=REPO, stderr=subprocess.PIPE
        )
        base_url = f"http://127.0.0.1:{port}"
        wait_healthy(base_url, proc=proc)
        return proc, base_url

    def sha256(self, path: Path) -> str:
        return self.inside(f"sha256sum {path}").stdout.split()[0]

    def close(self) -> None:
        self.holder.kill()
        self.holder.wait()


def stop(proc: subprocess.Popen[bytes]) -> str:
    """SIGTERM, wait for the clean shutdown; what the service wrote to stderr."""
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    # uvicorn shuts down cleanly, then re-raises the signal it caught: -SIGTERM is a clean exit
    assert proc.returncode in (0, -signal.SIGTERM), err.decode(errors="replace")
    return err.decode(errors="replace")


def assert_refused_read_only(r: httpx.Response) -> None:
    assert r.status_code == 503, r.text
    item = r.json()["detail"][0]
    assert item["type"] == "store_read_only" and "read-only" in item["msg"], item


def reads(c: httpx.Client, query: dict[str, Any], pair: dict[str, Any]) -> dict[str, Any]:
    """Every read answer the robots and operators use, as comparable JSON (status, body)."""
    robots = c.get("/robots").json()["robots"]
    distance = c.post("/distance", json=pair)
    return {
        "localize": c.post("/localize", json=query).json(),
        "models": c.get("/models").json(),
        "world": c.get("/world").json(),
        "robots": [(r["robot_id"], r["n_observations"]) for r in robots],
        "distance": (distance.status_code, distance.json()),
        "observations": len(c.get("/observations", params={"limit": 10_000}).json()["observations"]),
    }


def dropped_read_only(c: httpx.Client) -> float:
    """``bearloc_bad_samples_dropped_total{source="zenoh",reason="store_read_only"}`` (0 when absent)."""
    for line in c.get("/metrics").text.splitlines():
        if line.startswith("bearloc_bad_samples_dropped_total{") and 'reason="store_read_only"' in line:
            return float(line.split()[-1])
    return 0.0


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[PrivateTmpfs]:
    if WHY_NOT is not None:
        pytest.skip(WHY_NOT)
    ns = PrivateTmpfs(tmp_path / "data")
    yield ns
    ns.close()


def test_read_only_at_start_serves_reads_refuses_writes_and_recovers(tmpfs: PrivateTmpfs) -> None:
    db = tmpfs.folder / "bearloc.db"
    zport = free_port()
    env = {
        **NO_RETRAIN,
        "BEARLOC_ZENOH__ENABLED": "true",
        "BEARLOC_ZENOH__LISTEN": json.dumps([f"tcp/127.0.0.1:{zport}"]),
        "BEARLOC_GRAPH__MIN_OBSERVATIONS": "50",
    }
    seen = survey(1, seed=9)
    query = {"bearings": seen[0]["bearings"]}
    pair = {"a": seen[0]["bearings"], "b": seen[5]["bearings"]}
    first, url = tmpfs.serve(db, env)
    with httpx.Client(base_url=url, timeout=60) as c:
        assert c.post("/observations", json={"observations": survey(10)}).status_code == 202
        assert c.post("/models/train", json={}).json()["version"] == 1
        assert c.post("/models/train", json={}).json()["version"] == 2
        before = reads(c, query, pair)
        assert before["distance"][0] == 200  # the graph part exists, so /distance is really exercised
    stop(first)  # a clean close checkpoints the WAL and removes -wal/-shm: only the main file is left
    assert tmpfs.inside(f"ls {tmpfs.folder}").stdout.split() == ["bearloc.db"]
    digest = tmpfs.sha256(db)
    tmpfs.inside(f"mount -o remount,ro {tmpfs.folder}")

    second, url = tmpfs.serve(db, env)
    with httpx.Client(base_url=url, timeout=60) as c:
        assert c.get("/healthz").status_code == 200
        ready = c.get("/readyz")
        assert ready.status_code == 503
        reason = ready.json()["error"]
        assert reason.startswith("store read-only:") and str(db) in reason and "model version 2" in reason, reason
        assert reads(c, query, pair) == before  # the last active model answers exactly as before

        assert_refused_read_only(c.post("/observations", json={"observations": survey(1, seed=3)}))
        assert_refused_read_only(c.post("/models/train", json={}))
        assert_refused_read_only(c.post("/models/1/activate"))
        assert_refused_read_only(c.post("/models/rollback"))
        assert_refused_read_only(c.delete("/models/1"))

        # zenoh: the robot is still localized (estimate from version 2), the sample is counted as lost
        with connect(zport) as session:
            estimates = session.declare_subscriber(wire.estimate_key(ROBOT), zenoh.handlers.FifoChannel(16))
            session.put(wire.observation_key(ROBOT), json.dumps(dict(seen[3], robot_id=ROBOT)))
            estimate = wire.Estimate.model_validate_json(recv(estimates.handler, "an estimate").payload.to_bytes())
            assert estimate.model_version == 2 and estimate.robot_id == ROBOT
            wait_for(lambda: dropped_read_only(c) == 1.0, "the zenoh sample counted as store_read_only")
        assert reads(c, query, pair) == before  # nothing stored, no model changed
        assert tmpfs.sha256(db) == digest  # not one byte of the file changed
        assert tmpfs.inside(f"ls {tmpfs.folder}").stdout.split() == ["bearloc.db"]

        tmpfs.inside(f"mount -o remount,rw {tmpfs.folder}")
        wait_for(lambda: c.get("/readyz").status_code == 200, "readiness back once the file is writable")
        after = survey(1, seed=4)
        assert c.post("/observations", json={"observations": after}).status_code == 202
        assert c.post("/models/train", json={}).json()["version"] == 3
        assert reads(c, query, pair)["observations"] == before["observations"] + len(after)
    err = stop(second)
    warnings = [line for line in err.splitlines() if "read-only" in line]
    # a clean WAL file on a read-only folder: mode=ro cannot create the -shm, immutable=1 is the safe way in
    assert any(str(db) in line and "refusing writes" in line and "immutable=1" in line for line in warnings), err
    assert any("writable again" in line for line in err.splitlines()), err
    assert "Traceback" not in err
    assert tmpfs.inside(_sql(str(db), "PRAGMA integrity_check")).stdout.strip() == "ok"


def test_missing_file_on_a_read_only_folder_refuses_to_start_with_one_clear_line(tmpfs: PrivateTmpfs) -> None:
    db = tmpfs.folder / "bearloc.db"
    tmpfs.inside(f"mount -o remount,ro {tmpfs.folder}")
    cmd = f"timeout 60 {sys.executable} -m service --host 127.0.0.1 --port {free_port()} --db {db}; echo exit=$?"
    env = {**os.environ, "BEARLOC_ZENOH__ENABLED": "false", "PYTHONPATH": str(REPO)}
    done = subprocess.run(
        ["nsenter", "-t", str(tmpfs.holder.pid), "-m", "sh", "-c", cmd],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert "exit=2" in done.stdout.splitlines(), done.stdout + done.stderr  # nothing to serve: no file, none creatable
    errors = [line for line in done.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and str(db) in errors[0] and "read-only file system" in errors[0], done.stderr
    assert "Traceback" not in done.stderr


def _chattr_works(folder: Path) -> str | None:
    """``None`` when ``chattr +i`` works on files under ``folder``, else why not."""
    if shutil.which("chattr") is None:
        return "chattr not installed"
    probe = folder / "chattr-probe"
    probe.write_bytes(b"x")
    done = subprocess.run(["chattr", "+i", str(probe)], capture_output=True, text=True)
    subprocess.run(["chattr", "-i", str(probe)], capture_output=True)
    probe.unlink()
    return None if done.returncode == 0 else f"chattr +i not supported here: {done.stderr.strip()}"


def _chattr(flag: str, *paths: Path) -> None:
    subprocess.run(["chattr", flag, *map(str, paths)], check=True)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_file_becoming_immutable_mid_run_turns_read_only_then_back(tmp_path: Path) -> None:
    why_not = _chattr_works(tmp_path)
    if why_not is not None:
        pytest.skip(why_not)
    folder = tmp_path / "data"
    folder.mkdir()
    db = folder / "bearloc.db"
    wal = db.with_name("bearloc.db-wal")
    seen = survey(1, seed=9)
    query = {"bearings": seen[0]["bearings"]}
    pair = {"a": seen[0]["bearings"], "b": seen[5]["bearings"]}
    server = ProcessServer(db, env=NO_RETRAIN).start()
    locked: list[Path] = []
    try:
        with httpx.Client(base_url=server.base_url, timeout=60) as c:
            assert c.post("/observations", json={"observations": survey(10)}).status_code == 202
            assert c.post("/models/train", json={}).json()["version"] == 1
            before = reads(c, query, pair)
            assert c.get("/readyz").status_code == 200
            locked = [db, wal, folder]
            _chattr("+i", *locked)
            digests = {p: _sha(p) for p in (db, wal)}
            wait_for(lambda: c.get("/readyz").status_code == 503, "readiness false once the file is immutable")
            assert c.get("/readyz").json()["error"].startswith("store read-only:")
            assert c.get("/healthz").status_code == 200
            assert_refused_read_only(c.post("/observations", json={"observations": survey(1, seed=3)}))
            assert_refused_read_only(c.post("/models/train", json={}))
            assert reads(c, query, pair) == before
            assert {p: _sha(p) for p in (db, wal)} == digests  # neither the file nor its WAL changed

            _chattr("-i", *locked)
            locked = []
            wait_for(lambda: c.get("/readyz").status_code == 200, "readiness back once the file is writable")
            after = survey(1, seed=4)
            assert c.post("/observations", json={"observations": after}).status_code == 202
            assert c.post("/models/train", json={}).json()["version"] == 2
    finally:
        if locked:
            _chattr("-i", *locked)
        assert server.stop() in (0, -signal.SIGTERM)
    with sqlite3.connect(db) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        assert conn.execute("SELECT COUNT(*) FROM observations").fetchone()[0] == before["observations"] + len(after)
