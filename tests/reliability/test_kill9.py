"""kill -9 of the service process during zenoh ingest and during training.

* Ingest: a robot publishes labelled observations over zenoh; an observation
  counts as acknowledged once its estimate came back (the node publishes it
  only after the store transaction committed).  After SIGKILL the SQLite file
  passes ``PRAGMA integrity_check`` and, after a restart, holds every
  acknowledged observation and the same active model.
* Training: SIGKILL while ``POST /models/train`` is running.  After a restart
  the active model is the last one fully written (the version before, since
  the new one never committed), it answers, and the file is intact.

The REST-ingest case is ``tests/e2e/test_restart.py``.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from pathlib import Path

import httpx
import zenoh

from service import wire
from tests.api.servers import ProcessServer, free_port, survey, walk
from tests.zenoh.conftest import connect

ROBOT = "k9-robot"
#: no background retrain (the engine's own, every graph.rebuild_every observations): the test decides what trains
NO_RETRAIN = {"BEARLOC_GRAPH__REBUILD_EVERY": str(10**9)}


def integrity(db: Path) -> str:
    """``PRAGMA integrity_check`` of the file as a fresh process would see it (WAL included)."""
    with sqlite3.connect(db) as conn:
        return str(conn.execute("PRAGMA integrity_check").fetchone()[0])


def stored_ts(base_url: str, robot: str) -> set[float]:
    """The ``t`` of every stored observation of ``robot``."""
    rows = httpx.get(base_url + "/observations", params={"robot": robot, "limit": 10_000}, timeout=30).json()
    return {o["t"] for o in rows["observations"]}


def test_kill9_during_zenoh_ingest_loses_no_acknowledged_observation(tmp_path: Path) -> None:
    db, zport = tmp_path / "bearloc.db", free_port()
    env = {
        **NO_RETRAIN,
        "BEARLOC_ZENOH__ENABLED": "true",
        "BEARLOC_ZENOH__LISTEN": json.dumps([f"tcp/127.0.0.1:{zport}"]),
    }
    first = ProcessServer(db, env=env).start()
    with httpx.Client(base_url=first.base_url, timeout=60) as c:
        assert c.post("/observations", json={"observations": survey(15)}).status_code == 202
        version = c.post("/models/train", json={}).json()["version"]

    acked: set[float] = set()
    enough = threading.Event()
    sent = [dict(o, robot_id=ROBOT, t=float(i)) for i, o in enumerate(survey(200, seed=5))]  # 3000 labelled

    with connect(zport) as session:

        def on_estimate(sample: zenoh.Sample) -> None:
            t = wire.Estimate.model_validate_json(sample.payload.to_bytes()).t
            assert t is not None
            acked.add(t)
            if len(acked) >= 400:
                enough.set()

        session.declare_subscriber(wire.estimate_key(ROBOT), on_estimate)
        pub = session.declare_publisher(wire.observation_key(ROBOT), congestion_control=zenoh.CongestionControl.BLOCK)

        def publish() -> None:
            for obs in sent:
                try:
                    pub.put(json.dumps(obs))
                except zenoh.ZError:
                    return
                time.sleep(0.0005)

        writer = threading.Thread(target=publish, daemon=True)
        writer.start()
        assert enough.wait(timeout=60), "estimates never came back"
        first.kill9()  # mid-ingest: the robot is still publishing
        snapshot = set(acked)
        writer.join(timeout=60)
    assert 400 <= len(snapshot) < len(sent), "the kill must land during ingest"
    assert integrity(db) == "ok"

    second = ProcessServer(db, env=NO_RETRAIN).start()
    try:
        assert snapshot <= stored_ts(second.base_url, ROBOT)
        assert httpx.get(second.base_url + "/models", timeout=30).json()["active"] == version
    finally:
        second.stop()


def test_kill9_during_training_keeps_the_last_fully_written_model(tmp_path: Path) -> None:
    db = tmp_path / "bearloc.db"
    env = {**NO_RETRAIN, "BEARLOC_GRAPH__MIN_OBSERVATIONS": "100", "BEARLOC_GRAPH__MAX_OBSERVATIONS": "2000"}
    first = ProcessServer(db, env=env).start()
    with httpx.Client(base_url=first.base_url, timeout=120) as c:
        assert c.post("/observations", json={"observations": survey(30)}).status_code == 202
        assert c.post("/observations", json={"observations": walk(2000, seed=3)}).status_code == 202
        started = time.monotonic()
        v1 = c.post("/models/train", json={}).json()["version"]
        took = time.monotonic() - started
        written = [m["version"] for m in c.get("/models").json()["models"]]

    outcome: dict[str, object] = {}

    def train() -> None:
        try:
            outcome["status"] = httpx.post(first.base_url + "/models/train", json={}, timeout=120).status_code
        except httpx.TransportError as exc:
            outcome["error"] = type(exc).__name__

    trainer = threading.Thread(target=train)
    trainer.start()
    time.sleep(took * 0.4)  # training the same data takes about as long again: this lands inside it
    first.kill9()
    trainer.join(timeout=60)
    assert "error" in outcome, f"training finished before the kill ({took:.2f} s): {outcome}"
    assert integrity(db) == "ok"

    second = ProcessServer(db, env=env).start()
    try:
        with httpx.Client(base_url=second.base_url, timeout=60) as c:
            models = c.get("/models").json()
            assert models["active"] == v1
            assert [m["version"] for m in models["models"]] == written  # nothing half-written was left behind
            r = c.post("/localize", json={"bearings": survey(1, seed=9)[0]["bearings"]})
            assert r.status_code == 200 and r.json()["model_version"] == v1
            assert c.get(f"/models/{v1}/report").status_code == 200
            assert c.get("/readyz").json()["model_version"] == v1
    finally:
        second.stop()
