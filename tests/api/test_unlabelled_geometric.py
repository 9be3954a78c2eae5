"""The geometric part learned without labels, on a real server: robots that only walk get positions and cells.

Unlabelled random walks (no position, no cell) are posted over REST; training
builds the geometric part from them (the site's frame from the site document's
landmark x/y, or, for a site that has none, from the room's extent and the step
length), the report says it was learned without labels, and localize answers
with geometric cells, positions and covariances, in either frame, across a
restart; the background retrain builds it too.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.core.angles import wrap
from service.core.bearing_frames import to_robot
from service.core.site import load_site_file
from service.core.walk import random_walk
from service.core.world import noisy_bearings, paper_world
from tests.api.servers import ThreadServer, settings_for

WORLD = paper_world()
GRAPH = {"step": 0.1, "min_observations": 100, "max_observations": 400, "som_rows": 3, "som_cols": 3}
#: the paper room without landmark x/y: the frame must come from the walls
BLIND = {
    "id": "blind",
    "width": 3.0,
    "height": 5.0,
    "rows": 5,
    "cols": 3,
    "landmarks": [{"id": f"L{i + 1}", "x": None, "y": None} for i in range(4)],
}
QUERIES = [(1.5, 2.5), (0.5, 0.5), (2.5, 4.5)]
LAB_FILE = "service/core/sites/lab.json"


def walk_rows(n: int, *, seed: int, robot: str, noise_deg: float = 1.0) -> list[dict[str, Any]]:
    """Unlabelled observations along one random walk of 0.1 m steps, with the robot's time."""
    rng = np.random.default_rng(seed)
    X = noisy_bearings(WORLD, random_walk(WORLD, n, 0.1, rng), math.radians(noise_deg), rng)
    return [{"robot_id": robot, "t": float(i), "bearings": [float(b) for b in X[i]]} for i in range(n)]


def walks() -> list[dict[str, Any]]:
    """Two robots' walks of 1,250 rows each, interleaved as they arrive."""
    a, b = walk_rows(1250, seed=1, robot="w1"), walk_rows(1250, seed=2, robot="w2")
    return [row for pair in zip(a, b, strict=True) for row in pair]


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, dict[str, Any], dict[str, Any]]]:
    """A store with the walks posted to the default site and to ``blind``, both trained: ``(db, answer, blind)``."""
    db = tmp_path_factory.mktemp("unlabelled") / "bearloc.db"
    settings = settings_for(db, graph={**GRAPH, "rebuild_every": None})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=120.0) as c:
        assert c.post("/sites", json=BLIND).status_code in (200, 201)
        rows = walks()
        assert c.post("/observations", json={"observations": rows}).status_code == 202
        assert c.post("/sites/blind/observations", json={"observations": rows}).status_code == 202
        answer, blind = c.post("/models/train", json={}), c.post("/sites/blind/models/train", json={})
        assert answer.status_code == 200, answer.text
        assert blind.status_code == 200, blind.text
        yield db, answer.json(), blind.json()


def _check_estimates(c: httpx.Client, prefix: str = "") -> list[dict[str, Any]]:
    out = []
    for x, y in QUERIES:
        body = {"bearings": WORLD.bearings([[x, y]])[0].tolist()}
        r = c.post(f"{prefix}/localize", json=body)
        assert r.status_code == 200, r.text
        est = r.json()
        assert est["metric"] == "geometric" and not est["unknown"]
        assert est["cell"] == int(WORLD.cell_of([[x, y]])[0])
        assert math.hypot(est["position"]["x"] - x, est["position"]["y"] - y) < 0.12
        assert est["position_covariance"] is not None and abs(sum(est["probabilities"]) - 1) < 1e-6
        out.append(est)
    return out


def test_walks_alone_give_a_geometric_model_framed_by_the_site_landmarks(
    trained: tuple[Path, dict[str, Any], dict[str, Any]],
) -> None:
    db, answer, _ = trained
    assert answer["parts"] == ["geometric", "graph", "som"]
    report = answer["geometric"]
    assert report["learned_without_labels"] is True and report["frame_from"] == "landmarks"
    assert report["n_determined"] == 4 and report["landmark_rms_error_m"] < 0.05
    assert all(lm["std_major_m"] is not None and lm["std_major_m"] < 0.05 for lm in report["landmarks"])
    assert {r: s["time_order"] for r, s in report["streams"].items()} == {"w1": True, "w2": True}
    assert "learned without labels" in answer["notes"]["geometric"]
    settings = settings_for(db, graph={**GRAPH, "rebuild_every": None})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=30.0) as c:  # a restart
        first = _check_estimates(c)
        assert c.get("/models/1/report").json()["geometric"]["learned_without_labels"] is True
        h = 0.7  # a robot-frame query of the same map: the heading comes back
        body = {"bearings": wrap(WORLD.bearings([[1.5, 2.5]])[0] - h).tolist(), "frame": "robot"}
        est = c.post("/localize", json=body).json()
        assert est["metric"] == "geometric" and abs(est["heading"] - h) < 0.05
        assert math.hypot(est["position"]["x"] - 1.5, est["position"]["y"] - 2.5) < 0.12
        # the SOM's neurons still come with a neuron metric
        assert c.post("/localize", json={"bearings": body["bearings"], "metric": "mahalanobis"}).json()["neuron"]
    assert first[0]["cell"] == 8


def test_a_site_without_landmark_positions_is_framed_by_its_walls(
    trained: tuple[Path, dict[str, Any], dict[str, Any]],
) -> None:
    db, _, blind = trained
    report = blind["geometric"]
    assert report["frame_from"] == "room+step" and report["scale_from_step"] is not None
    assert report["landmark_rms_error_m"] is None  # the document has no x/y to compare with
    learned = np.array([[lm["x"], lm["y"]] for lm in report["landmarks"]])
    assert np.sqrt(np.mean(np.sum((learned - WORLD.landmarks) ** 2, axis=1))) < 0.2
    settings = settings_for(db, graph={**GRAPH, "rebuild_every": None})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=30.0) as c:
        _check_estimates(c, "/sites/blind")


def test_the_background_retrain_learns_it_too(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "bg.db", graph={**GRAPH, "rebuild_every": 1200})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60.0) as c:
        assert c.post("/observations", json={"observations": walk_rows(1200, seed=4, robot="solo")}).status_code == 202
        deadline = time.monotonic() + 120.0
        while c.get("/models").json()["active"] is None:
            assert time.monotonic() < deadline, "no background version"
            time.sleep(0.2)
        models = c.get("/models").json()["models"]
        assert "geometric" in models[-1]["parts"]
        _check_estimates(c)


def test_robot_frame_walks_learn_the_map_and_the_headings(tmp_path: Path) -> None:
    lab = load_site_file(LAB_FILE)
    world = lab.world
    rng = np.random.default_rng(9)
    P = random_walk(world, 2000, 0.1, rng)
    d = np.diff(P, axis=0)
    heading = np.r_[np.arctan2(d[:, 1], d[:, 0]), 0.0]  # the robot faces the way it walks; no compass
    X = to_robot(noisy_bearings(world, P, math.radians(1.0), rng), heading)
    rows = [{"robot_id": "r", "t": float(i), "frame": "robot", "bearings": X[i].tolist()} for i in range(len(X))]
    settings = settings_for(tmp_path / "robot.db", graph={**GRAPH, "rebuild_every": None})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=120.0) as c:
        assert c.post("/sites", json=lab.to_document()).status_code in (200, 201)
        assert c.post("/sites/lab/observations", json={"observations": rows}).status_code == 202
        answer = c.post("/sites/lab/models/train", json={})
        assert answer.status_code == 200, answer.text
        report = answer.json()["geometric"]
        assert report["frame"] == "robot" and report["headings"] == "learned" and report["frame_from"] == "landmarks"
        assert report["landmark_rms_error_m"] < 0.02
        x, y, h = 3.0, 2.0, -2.0
        body = {"bearings": wrap(world.bearings([[x, y]])[0] - h).tolist(), "frame": "robot"}
        est = c.post("/sites/lab/localize", json=body).json()
        assert est["metric"] == "geometric" and abs(float(wrap(est["heading"] - h))) < 0.02
        assert math.hypot(est["position"]["x"] - x, est["position"]["y"] - y) < 0.05
