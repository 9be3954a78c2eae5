"""POST /localize against a real server: single, batch, units, measures, and 409 before a model exists."""

from __future__ import annotations

import math

import httpx
import numpy as np

from service.core.world import paper_world

WORLD = paper_world()


def _query(x: float, y: float, **extra: object) -> dict[str, object]:
    return {"bearings": list(map(float, WORLD.bearings((x, y)))), **extra}


def test_localize_before_any_model_is_409(client: httpx.Client) -> None:
    r = client.post("/localize", json=_query(1.5, 2.5))
    assert r.status_code == 409
    assert "no model" in r.json()["detail"][0]["msg"]


def test_localize_finds_the_cell_of_a_noise_free_vector(tclient: httpx.Client) -> None:
    # centre of cell 8 (row 2, col 1 of the 3 x 5 grid)
    r = tclient.post("/localize", json=_query(1.5, 2.5, metric="mahalanobis"))
    assert r.status_code == 200, r.text
    est = r.json()
    assert est["cell"] == 8
    assert math.isclose(sum(est["probabilities"]), 1.0, rel_tol=1e-9)
    assert len(est["probabilities"]) == WORLD.n_cells
    assert est["metric"] == "mahalanobis"
    assert est["model_version"] >= 1
    centres = WORLD.cell_centres()
    expected = np.asarray(est["probabilities"]) @ centres
    assert np.allclose([est["position"]["x"], est["position"]["y"]], expected)
    assert est["unknown"] is False


def test_auto_uses_the_measure_with_the_best_held_out_accuracy(tclient: httpx.Client) -> None:
    models = tclient.get("/models").json()
    active = next(m for m in models["models"] if m["active"])
    best = max(active["accuracy"], key=lambda k: active["accuracy"][k])
    est = tclient.post("/localize", json=_query(0.5, 0.5)).json()
    assert active["accuracy"][est["metric"]] == active["accuracy"][best]


def test_every_measure_and_degrees(tclient: httpx.Client) -> None:
    rad = _query(2.5, 4.5)
    deg = {"bearings": [math.degrees(b) for b in rad["bearings"]], "unit": "deg"}  # type: ignore[union-attr]
    for metric in ("euclidean", "naive_bayes", "mahalanobis"):
        a = tclient.post("/localize", json={**rad, "metric": metric}).json()
        b = tclient.post("/localize", json={**deg, "metric": metric}).json()
        assert a["cell"] == b["cell"] == 15
        assert np.allclose(a["probabilities"], b["probabilities"])


def test_unseen_landmarks_are_null(tclient: httpx.Client) -> None:
    q = _query(0.5, 4.5)
    q["bearings"][1] = None  # type: ignore[index]
    r = tclient.post("/localize", json=q)
    assert r.status_code == 200, r.text
    assert r.json()["cell"] == 13


def test_batch_answers_in_order(tclient: httpx.Client) -> None:
    spots = [(0.5, 0.5), (2.5, 0.5), (1.5, 2.5), (2.5, 4.5)]
    queries = [_query(x, y, robot_id=f"r{i}") for i, (x, y) in enumerate(spots)]
    queries[1]["metric"] = "euclidean"
    r = tclient.post("/localize", json={"queries": queries})
    assert r.status_code == 200, r.text
    estimates = r.json()["estimates"]
    assert [e["cell"] for e in estimates] == [1, 3, 8, 15]
    assert [e["robot_id"] for e in estimates] == ["r0", "r1", "r2", "r3"]
    assert estimates[1]["metric"] == "euclidean"


def test_a_far_away_vector_is_unknown(tclient: httpx.Client) -> None:
    # bearings of a point far outside the room fit no cell
    r = tclient.post("/localize", json=_query(40.0, -30.0, metric="mahalanobis"))
    assert r.status_code == 200
    assert r.json()["unknown"] is True
