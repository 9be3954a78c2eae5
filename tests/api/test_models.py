"""Model versions over REST: train, list, activate, roll back, delete, report, and /distance with a graph."""

from __future__ import annotations

import time
from pathlib import Path

import httpx

from service.core.world import paper_world
from tests.api.servers import ThreadServer, settings_for, survey, walk

WORLD = paper_world()


def cells_only(rows: list[dict[str, object]]) -> list[dict[str, object]]:
    """Survey rows labelled by their cell alone (no position: no geometric part can be learned from them)."""
    out = []
    for row in rows:
        p = row["position"]
        assert isinstance(p, dict)
        cell = int(WORLD.cell_of([[p["x"], p["y"]]])[0])
        out.append({k: v for k, v in row.items() if k != "position"} | {"cell": cell})
    return out


def test_train_needs_labelled_data(client: httpx.Client) -> None:
    r = client.post("/models/train")
    assert r.status_code == 409
    assert "labelled" in r.json()["detail"][0]["msg"]


def test_version_life_cycle(client: httpx.Client) -> None:
    assert client.post("/observations", json={"observations": survey(20, seed=3)}).status_code == 202
    first = client.post("/models/train", json={}).json()
    assert first["version"] == 1 and first["active"] is True
    # 300 complete rows >= graph.min_observations (100)
    assert first["parts"] == ["cells", "robot_cells", "geometric", "graph", "som"]
    assert set(first["accuracy"]) == {"euclidean", "naive_bayes", "mahalanobis", "geometric"}
    assert set(first["accuracy_robot"]) == {"euclidean", "naive_bayes", "mahalanobis", "geometric"}
    second = client.post("/models/train", json={"activate": False}).json()
    assert second["version"] == 2 and second["active"] is False
    listing = client.get("/models").json()
    assert listing["active"] == 1
    assert [m["version"] for m in listing["models"]] == [1, 2]
    assert client.get("/readyz").json() == {"ready": True, "model_version": 1}

    assert client.post("/models/2/activate").json()["version"] == 2
    assert client.post("/localize", json={"bearings": survey(1)[0]["bearings"]}).json()["model_version"] == 2
    r = client.delete("/models/2")
    assert r.status_code == 409 and r.json()["detail"][0]["loc"] == ["path", "version"]
    assert client.post("/models/rollback").json()["version"] == 1
    assert client.get("/models").json()["active"] == 1
    assert client.delete("/models/2").status_code == 204
    assert [m["version"] for m in client.get("/models").json()["models"]] == [1]
    assert client.post("/models/rollback").status_code == 409  # nothing earlier left
    metrics = client.get("/metrics").text
    assert 'bearloc_model_version{site="paper"} 1.0' in metrics


def test_report(tclient: httpx.Client) -> None:
    active = tclient.get("/models").json()["active"]
    rep = tclient.get(f"/models/{active}/report").json()
    assert rep["version"] == active and rep["active"] is True
    n = WORLD.n_cells
    assert len(rep["counts"]) == n and sum(rep["counts"]) == rep["n_observations"] == 30 * n
    assert rep["n_held_out"] + rep["n_train"] == 30 * n
    for metric in ("euclidean", "naive_bayes", "mahalanobis"):
        matrix = rep["confusion"][metric]
        assert len(matrix) == n and all(len(row) == n for row in matrix)
        assert sum(map(sum, matrix)) == rep["n_held_out"]
        diagonal = sum(matrix[i][i] for i in range(n))
        assert abs(diagonal / rep["n_held_out"] - rep["accuracy"][metric]) < 1e-9


def test_distance_with_a_graph(tclient: httpx.Client) -> None:
    info = tclient.get("/models").json()
    assert "graph" in next(m for m in info["models"] if m["active"])["parts"]
    a = list(map(float, WORLD.bearings((0.5, 0.5))))
    b = list(map(float, WORLD.bearings((2.5, 4.5))))
    near = list(map(float, WORLD.bearings((0.6, 0.5))))
    far = tclient.post("/distance", json={"a": a, "b": b})
    assert far.status_code == 200, far.text
    answer = far.json()
    assert answer["unit"] == "m"  # survey positions give the metre scale
    assert answer["distance"] > 0 and len(answer["path"]) >= 2
    close = tclient.post("/distance", json={"a": a, "b": near}).json()
    assert close["distance"] < answer["distance"]
    r = tclient.post("/distance", json={"a": a, "b": b[:2]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "b"]


def test_too_few_rows_for_a_graph_gives_a_cells_only_model_and_distance_stays_409(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 1000, "max_observations": 2000})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url) as c:
        c.post("/observations", json={"observations": survey(12, seed=5) + walk(50)})
        trained = c.post("/models/train").json()
        assert trained["parts"] == ["cells", "robot_cells", "geometric"]
        report = c.get(f"/models/{trained['version']}/report").json()
        assert "graph.min_observations=1000" in report["graph"]
        a = survey(1)[0]["bearings"]
        r = c.post("/distance", json={"a": a, "b": a})
        assert r.status_code == 409 and "graph" in r.json()["detail"][0]["msg"]


def test_too_few_labelled_rows_per_cell_is_409(client: httpx.Client) -> None:
    client.post("/observations", json={"observations": cells_only(survey(3))})
    r = client.post("/models/train")
    assert r.status_code == 409
    assert "min_samples" in r.json()["detail"][0]["msg"]
    assert client.get("/models").json() == {"models": [], "active": None}


def test_background_retrain_after_rebuild_every_new_observations(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={"rebuild_every": 300, "min_observations": 100})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url) as c:
        c.post("/observations", json={"observations": survey(12)})
        assert c.post("/models/train").json()["version"] == 1
        c.post("/observations", json={"observations": walk(299)})
        assert [m["version"] for m in c.get("/models").json()["models"]] == [1]  # 299 < 300: no retrain
        c.post("/observations", json={"observations": walk(1, seed=2)})  # the 300th: a retrain starts
        deadline = time.monotonic() + 60
        while c.get("/models").json()["active"] != 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        listing = c.get("/models").json()
        assert listing["active"] == 2
        report = c.get("/models/2/report").json()
        assert report["parts"] == ["cells", "robot_cells", "geometric", "graph", "som"]
        assert report["watermark"] == 12 * 15 + 300


def test_a_rollback_is_not_undone_by_the_next_observation_nor_after_a_restart(tmp_path: Path) -> None:
    """The background retrain counts new observations from the newest version's data, not the active one's."""
    settings = settings_for(tmp_path / "db.sqlite", graph={"rebuild_every": 300, "min_observations": 100})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url) as c:
        c.post("/observations", json={"observations": survey(12)})
        assert c.post("/models/train").json()["version"] == 1
        c.post("/observations", json={"observations": walk(300)})  # a background retrain: version 2 active
        deadline = time.monotonic() + 60
        while c.get("/models").json()["active"] != 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        while srv.runtime.engine.retraining:
            time.sleep(0.05)
        assert c.post("/models/rollback").json()["version"] == 1
        c.post("/observations", json={"observations": walk(5, seed=3)})
        assert not srv.runtime.engine.retraining
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url) as c:
        c.post("/observations", json={"observations": walk(5, seed=4)})
        assert not srv.runtime.engine.retraining
        listing = c.get("/models").json()
        assert (listing["active"], [m["version"] for m in listing["models"]]) == (1, [1, 2])


def test_training_says_which_landmark_no_labelled_row_sees(client: httpx.Client) -> None:
    rows = cells_only(survey(20))
    for row in rows:
        row["bearings"][3] = None  # type: ignore[index]
    assert client.post("/observations", json={"observations": rows}).status_code == 202
    r = client.post("/models/train")
    assert r.status_code == 409
    assert "landmark 4 is seen in none of them" in r.json()["detail"][0]["msg"]


def test_a_few_rows_with_positions_give_a_geometric_version_and_say_why_the_cells_are_missing(
    client: httpx.Client,
) -> None:
    # 3 rows per cell are too few for any cell model, but plenty to learn where 4 landmarks are
    client.post("/observations", json={"observations": survey(3)})
    r = client.post("/models/train")
    assert r.status_code == 200, r.text
    trained = r.json()
    assert trained["parts"] == ["geometric"] and trained["coverage"] == 0.0
    assert "min_samples" in trained["notes"]["cells"] and "min_samples" in trained["notes"]["robot_cells"]
    assert trained["geometric"]["n_determined"] >= 3
    centre = WORLD.bearings([[1.5, 2.5]])[0].tolist()  # the middle of cell 8
    est = client.post("/localize", json={"bearings": centre}).json()
    assert est["metric"] == "geometric" and est["cell"] == 8
    r = client.post("/localize", json={"bearings": centre, "metric": "mahalanobis"})
    assert r.status_code == 409 and r.json()["detail"][0]["loc"] == ["body", "metric"]


def test_robots_with_too_short_streams_leave_the_graph_out_not_the_model(tmp_path: Path) -> None:
    """Thousands of robots with one observation each: no walk to learn from, so no graph part, but the labelled
    data still trains the cell part (it used to fail the whole training with a 422 about "segments")."""
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 100, "max_observations": 400})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        c.post("/observations", json={"observations": survey(12)})
        lone = [{**row, "robot_id": f"r{i}"} for i, row in enumerate(walk(400))]
        assert c.post("/observations", json={"observations": lone}).status_code == 202
        trained = c.post("/models/train")
        assert trained.status_code == 200, trained.text
        assert trained.json()["parts"] == ["cells", "robot_cells", "geometric"]
        report = c.get(f"/models/{trained.json()['version']}/report").json()
        assert "fewer than 3 rows" in report["graph"]
