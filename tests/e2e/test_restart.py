"""Durability: kill -9 the server during ingest; after a restart every acknowledged observation is there,
the same model version is active, and the model is exactly the one the stored data defines.
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path

import httpx
import numpy as np

from service import wire
from service.core.classifier import CellClassifier
from service.core.stats import CellStats
from service.core.world import paper_world
from service.settings import ModelSettings
from tests.api.servers import ProcessServer, survey, walk

WORLD = paper_world()
QUERIES = [list(map(float, WORLD.bearings(p))) for p in ((0.4, 0.6), (1.5, 2.5), (2.2, 4.1))]
ENV = {"BEARLOC_MODEL__SNAPSHOT_EVERY_N": "1"}


def _probabilities(c: httpx.Client) -> dict[str, np.ndarray]:
    out = {}
    for metric in wire.MEASURES:
        r = c.post("/localize", json={"queries": [{"bearings": q, "metric": metric} for q in QUERIES]})
        assert r.status_code == 200, r.text
        out[metric] = np.array([e["probabilities"] for e in r.json()["estimates"]])
    return out


def _neuron_probabilities(c: httpx.Client) -> dict[str, list[list[float]]]:
    """The SOM part's answers to QUERIES per measure (not updated online, so a restart must give them bit for bit)."""
    out = {}
    for metric in wire.MEASURES:
        r = c.post("/localize", json={"queries": [{"bearings": q, "metric": metric} for q in QUERIES]})
        assert r.status_code == 200, r.text
        out[metric] = [e["neuron_probabilities"] for e in r.json()["estimates"]]
        assert all(p is not None for p in out[metric]), "the trained model has a SOM part"
    return out


def _expected_from_store(c: httpx.Client) -> dict[str, np.ndarray]:
    """The model the stored labelled observations define: statistics of all of them, default classifier options."""
    rows = c.get("/observations", params={"limit": 10_000}).json()["observations"]
    labelled = sorted((r for r in rows if r["cell"] is not None), key=lambda r: r["id"])
    X = np.array([[np.nan if b is None else b for b in r["bearings"]] for r in labelled])
    cells = np.array([r["cell"] for r in labelled])
    m = ModelSettings()
    clf = CellClassifier.from_stats(
        CellStats.from_data(X, cells, WORLD.n_cells), reg=m.reg, min_samples=m.min_samples, priors=m.priors
    )
    return {metric: clf.predict_proba(np.array(QUERIES), metric) for metric in wire.MEASURES}


def test_kill9_during_ingest_loses_nothing_acknowledged(tmp_path: Path) -> None:
    db = tmp_path / "bearloc.db"
    first = ProcessServer(db, env=ENV).start()
    with httpx.Client(base_url=first.base_url, timeout=30) as c:
        assert c.post("/observations", json={"observations": survey(20)}).status_code == 202
        trained = c.post("/models/train").json()
        version = trained["version"]
        assert c.get("/models").json()["active"] == version
        neurons = _neuron_probabilities(c)

    acked: set[tuple[str, float]] = set()
    enough = threading.Event()
    labelled = survey(40, seed=7, robot="late-surveyor")
    unlabelled = walk(600, seed=8, robot="late-walker")

    def ingest() -> None:
        with httpx.Client(base_url=first.base_url, timeout=5) as c:
            for k in range(0, 600, 10):
                batch = labelled[k : k + 10] + unlabelled[k : k + 10]
                try:
                    r = c.post("/observations", json={"observations": batch})
                except httpx.TransportError:
                    return  # the server died under us: this batch was never acknowledged
                if r.status_code == 202:
                    acked.update((o["robot_id"], o["t"]) for o in batch)
                if len(acked) >= 200:
                    enough.set()
        enough.set()

    writer = threading.Thread(target=ingest)
    writer.start()
    assert enough.wait(timeout=60)
    first.kill9()  # mid-ingest: the writer is still posting
    writer.join(timeout=60)
    assert 200 <= len(acked) < 1200, "the kill must land during ingest"

    second = ProcessServer(db, env=ENV).start()
    try:
        with httpx.Client(base_url=second.base_url, timeout=30) as c:
            stored = {
                (o["robot_id"], o["t"]) for o in c.get("/observations", params={"limit": 10_000}).json()["observations"]
            }
            assert acked <= stored
            assert c.get("/models").json()["active"] == version
            restored = _probabilities(c)
            expected = _expected_from_store(c)
            for metric in wire.MEASURES:
                assert np.allclose(restored[metric], expected[metric], rtol=1e-6, atol=1e-9), metric
            assert _neuron_probabilities(c) == neurons
    finally:
        # uvicorn re-raises the captured SIGTERM after its graceful shutdown, hence -15 rather than 0;
        # the lifespan shutdown closed every SQLite connection, which checkpoints and removes the WAL file
        assert second.stop() in (0, -signal.SIGTERM)
        assert not db.with_name(db.name + "-wal").exists()

    third = ProcessServer(db, env=ENV).start()
    try:
        with httpx.Client(base_url=third.base_url, timeout=30) as c:
            assert c.get("/models").json()["active"] == version
            again = _probabilities(c)
            for metric in wire.MEASURES:
                assert np.array_equal(again[metric], restored[metric]), metric
            assert _neuron_probabilities(c) == neurons
    finally:
        third.stop()
