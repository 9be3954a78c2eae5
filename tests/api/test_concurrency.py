"""Concurrent ingest and localize on a real server: no error, and every estimate comes from one whole model."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from service.core.world import paper_world
from tests.api.servers import ThreadServer, settings_for, survey

WORLD = paper_world()
CENTRES = WORLD.cell_centres()


def _consistent(est: dict[str, object]) -> bool:
    """An estimate from a whole (not torn) model: probabilities sum to 1, cell = argmax, position = P @ centres
    (the geometric measure's position is its maximum-likelihood point instead)."""
    p = np.asarray(est["probabilities"])
    pos = est["position"]
    assert isinstance(pos, dict)
    return bool(
        p.shape == (WORLD.n_cells,)
        and abs(p.sum() - 1.0) < 1e-9
        and int(np.argmax(p)) + 1 == est["cell"]
        and (est["metric"] == "geometric" or np.allclose(p @ CENTRES, [pos["x"], pos["y"]]))
    )


def test_concurrent_ingest_localize_and_retrain(tmp_path: Path) -> None:
    # publish a new snapshot every 5 labelled observations so readers race many swaps
    settings = settings_for(tmp_path / "db.sqlite", model={"snapshot_every_n": 5, "snapshot_every_s": 0.05})
    with ThreadServer(settings) as srv:
        with httpx.Client(base_url=srv.base_url) as c:
            assert c.post("/observations", json={"observations": survey(20)}).status_code == 202
            assert c.post("/models/train").status_code == 200
        batches = [survey(1, seed=100 + i, robot=f"w{i % 3}") for i in range(60)]
        query = {"bearings": list(map(float, WORLD.bearings((1.5, 2.5))))}
        stop = threading.Event()
        failures: list[str] = []
        estimates: list[dict[str, object]] = []

        def ingest(chunk: list[list[dict[str, object]]]) -> int:
            with httpx.Client(base_url=srv.base_url, timeout=30) as c:
                for b in chunk:
                    r = c.post("/observations", json={"observations": b})
                    if r.status_code != 202:
                        failures.append(f"ingest {r.status_code} {r.text}")
            return len(chunk)

        def localize() -> None:
            with httpx.Client(base_url=srv.base_url, timeout=30) as c:
                while not stop.is_set():
                    r = c.post("/localize", json={"queries": [query, {**query, "metric": "naive_bayes"}]})
                    if r.status_code != 200:
                        failures.append(f"localize {r.status_code} {r.text}")
                        continue
                    estimates.extend(r.json()["estimates"])

        def retrain() -> None:
            with httpx.Client(base_url=srv.base_url, timeout=30) as c:
                for _ in range(2):
                    r = c.post("/models/train")
                    if r.status_code != 200:
                        failures.append(f"train {r.status_code} {r.text}")

        with ThreadPoolExecutor(max_workers=6) as pool:
            readers = [pool.submit(localize) for _ in range(2)]
            trainer = pool.submit(retrain)
            writers = [pool.submit(ingest, batches[i::3]) for i in range(3)]
            assert sum(w.result() for w in writers) == 60  # batches of 15 (one per cell)
            trainer.result()
            stop.set()
            for r in readers:
                r.result()

        assert failures == []
        assert estimates and all(_consistent(e) for e in estimates)
        assert all(e["cell"] == 8 for e in estimates)
        with httpx.Client(base_url=srv.base_url) as c:
            assert len(c.get("/observations", params={"limit": 10_000}).json()["observations"]) == 20 * 15 + 60 * 15
            assert c.get("/models").json()["active"] == 3
