"""The geometric measure and robot-frame bearings over REST, on a real server: localize in either frame, auto per
frame, the train report, bad frames and headings refused naming the field, a survey without positions, restarts."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service import wire
from service.core.angles import wrap
from service.core.world import paper_world
from tests.api.servers import ThreadServer, settings_for, survey

WORLD = paper_world()
CENTRE_8 = (1.5, 2.5)
OLD_FIELDS = [
    "cell",
    "probabilities",
    "position",
    "unknown",
    "metric",
    "model_version",
    "robot_id",
    "t",
    "neuron",
    "neuron_probabilities",
]
NEW_FIELDS = ["position_covariance", "heading", "heading_std", "unknown_reason"]


def robot_survey(n_per_cell: int, *, seed: int = 5, noise: float = 0.02) -> list[dict[str, Any]]:
    """A survey in the robot frame: each row's bearings turned by a random heading, sent with that heading."""
    rng = np.random.default_rng(seed)
    rows = survey(n_per_cell, seed=seed, noise=noise, robot="compassless")
    for row in rows:
        h = float(rng.uniform(-math.pi, math.pi))
        row["bearings"] = wrap(np.asarray(row["bearings"]) - h).tolist()
        row["frame"], row["heading"] = "robot", h
    return rows


def bearings_at(x: float, y: float, heading: float | None = None) -> list[float]:
    """The true bearings at ``(x, y)``: world frame, or robot frame seen with ``heading``."""
    b = WORLD.bearings([[x, y]])[0]
    return (b if heading is None else wrap(b - heading)).tolist()


@pytest.fixture(scope="module")
def both(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ThreadServer, dict[str, Any]]]:
    """A server with a world-frame and a robot-frame survey stored and trained (no graph): and its train answer."""
    db = tmp_path_factory.mktemp("geometric") / "bearloc.db"
    with ThreadServer(settings_for(db, graph={"enabled": False})) as srv, httpx.Client(base_url=srv.base_url) as c:
        assert c.post("/observations", json={"observations": survey(20) + robot_survey(12)}).status_code == 202
        r = c.post("/models/train", json={})
        assert r.status_code == 200, r.text
        yield srv, r.json()


@pytest.fixture
def gclient(both: tuple[ThreadServer, dict[str, Any]]) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=both[0].base_url, timeout=30.0) as c:
        yield c


def _ok(r: httpx.Response) -> dict[str, Any]:
    assert r.status_code == 200, r.text
    body = r.json()
    assert isinstance(body, dict)
    return body


def _loc(r: httpx.Response) -> list[object]:
    assert r.status_code == 422, r.text
    return list(r.json()["detail"][0]["loc"])


def test_the_version_has_every_part_and_reports_the_learned_landmarks(both: tuple[ThreadServer, dict]) -> None:
    _, trained = both
    assert trained["parts"] == ["cells", "robot_cells", "geometric"]
    assert set(trained["accuracy"]) == set(trained["accuracy_robot"]) == set(wire.ALL_MEASURES)
    geo = trained["geometric"]
    assert geo["n_determined"] == 4 and geo["n_robot_frame"] == 12 * 15 and geo["headings"] == "given"
    assert 0.5 < geo["sigma_deg"] < 2.0  # 0.02 rad of noise is 1.15 degrees
    for row, (x, y) in zip(geo["landmarks"], WORLD.landmarks, strict=True):
        assert row["determined"] and row["given"] == {"x": x, "y": y}
        assert row["difference_m"] < 0.1 and row["std_major_m"] < 0.1


def test_geometric_localize_gives_the_ml_position_and_its_covariance(gclient: httpx.Client) -> None:
    est = _ok(gclient.post("/localize", json={"bearings": bearings_at(*CENTRE_8), "metric": "geometric"}))
    assert list(est) == OLD_FIELDS + NEW_FIELDS  # the existing fields first, in their order; the new at the end
    assert est["metric"] == "geometric" and est["cell"] == 8 and not est["unknown"]
    assert est["unknown_reason"] is None and est["heading"] is None and est["heading_std"] is None
    assert sum(est["probabilities"]) == pytest.approx(1.0)
    assert math.hypot(est["position"]["x"] - 1.5, est["position"]["y"] - 2.5) < 0.05
    cov = np.array(est["position_covariance"])
    assert cov.shape == (2, 2) and cov[0, 1] == cov[1, 0] and np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.sqrt(np.trace(cov)) < 0.3  # 1 degree of noise, four landmarks: centimetres to decimetres


def test_cell_measures_answer_the_covariance_of_their_posterior(gclient: httpx.Client) -> None:
    for metric in wire.MEASURES:
        est = _ok(gclient.post("/localize", json={"bearings": bearings_at(*CENTRE_8), "metric": metric}))
        p = np.array(est["probabilities"])
        centres = WORLD.cell_centres()
        mean = p @ centres
        d = centres - mean
        assert np.allclose(est["position_covariance"], (p[:, None] * d).T @ d, atol=1e-9)
        assert est["heading"] is None and est["heading_std"] is None


def test_a_robot_frame_query_is_answered_with_a_heading_near_the_truth(gclient: httpx.Client) -> None:
    for heading in (2.0, -2.9, 0.4):
        q = {"bearings": bearings_at(0.7, 4.2, heading), "frame": "robot", "metric": "geometric"}
        est = _ok(gclient.post("/localize", json=q))
        assert est["cell"] == 13 and math.hypot(est["position"]["x"] - 0.7, est["position"]["y"] - 4.2) < 0.05
        assert abs(float(wrap(est["heading"] - heading))) < 0.02 and 0 < est["heading_std"] < 0.05
        assert np.array(est["position_covariance"]).shape == (2, 2)


def test_robot_frame_cell_measures_answer_from_heading_invariant_features(gclient: httpx.Client) -> None:
    for metric in (*wire.MEASURES, "auto"):
        for heading in (1.0, -2.5):
            q = {"bearings": bearings_at(*CENTRE_8, heading), "frame": "robot", "metric": metric}
            est = _ok(gclient.post("/localize", json=q))
            assert est["cell"] == 8 and not est["unknown"], (metric, heading)
    # the same vector in the world frame, turned: the world-frame cell measures place it elsewhere or call it unknown
    turned = _ok(gclient.post("/localize", json={"bearings": bearings_at(*CENTRE_8, 1.0), "metric": "mahalanobis"}))
    assert turned["cell"] != 8 or turned["unknown"]


def test_auto_picks_the_best_held_out_measure_of_each_frame(gclient: httpx.Client) -> None:
    active = next(m for m in gclient.get("/models").json()["models"] if m["active"])
    for frame, accuracy in (("world", active["accuracy"]), ("robot", active["accuracy_robot"])):
        est = _ok(gclient.post("/localize", json={"bearings": bearings_at(*CENTRE_8), "frame": frame}))
        assert accuracy[est["metric"]] == max(accuracy.values()), frame


def test_a_batch_mixes_frames_and_measures_in_order(gclient: httpx.Client) -> None:
    queries = [
        {"bearings": bearings_at(*CENTRE_8), "metric": "geometric"},
        {"bearings": bearings_at(*CENTRE_8, 1.0), "frame": "robot", "metric": "naive_bayes"},
        {"bearings": bearings_at(*CENTRE_8, 1.0), "frame": "robot", "metric": "geometric"},
        {"bearings": bearings_at(*CENTRE_8), "metric": "euclidean"},
    ]
    got = _ok(gclient.post("/localize", json={"queries": queries}))["estimates"]
    assert [e["metric"] for e in got] == ["geometric", "naive_bayes", "geometric", "euclidean"]
    assert [e["heading"] is None for e in got] == [True, True, False, True]
    for q, e in zip(queries, got, strict=True):  # each as it is answered alone
        assert e == _ok(gclient.post("/localize", json=q))


def test_too_few_landmarks_is_unknown_with_the_reason(gclient: httpx.Client) -> None:
    b: list[float | None] = list(bearings_at(*CENTRE_8, 0.3))
    b[1] = b[2] = None  # two seen: enough in the world frame, too few for x, y and heading
    est = _ok(gclient.post("/localize", json={"bearings": b, "frame": "robot", "metric": "geometric"}))
    assert est["unknown"] and est["cell"] is None and est["position"] is None
    assert est["position_covariance"] is None and "too few" in est["unknown_reason"]
    assert sum(est["probabilities"]) == pytest.approx(1.0)
    far = _ok(gclient.post("/localize", json={"bearings": [1.0, 1.0, 1.0, 1.0], "metric": "geometric"}))
    assert far["unknown"] and far["unknown_reason"]


def test_bad_frames_and_headings_are_refused_naming_the_field(gclient: httpx.Client) -> None:
    b = bearings_at(*CENTRE_8)
    assert _loc(gclient.post("/localize", json={"bearings": b, "frame": "compass"})) == ["body", "frame"]
    assert _loc(gclient.post("/localize", json={"bearings": b, "metric": "sonar"})) == ["body", "metric"]
    batch = {"queries": [{"bearings": b}, {"bearings": b, "frame": 1}]}
    assert _loc(gclient.post("/localize", json=batch)) == ["body", "queries", 1, "frame"]
    good = {"robot_id": "h", "bearings": b, "position": {"x": 1.5, "y": 2.5}, "frame": "robot"}
    before = len(gclient.get("/observations?robot=h").json()["observations"])
    for bad in (
        {**good, "frame": "world", "heading": 0.5},  # a heading belongs to the robot frame
        {**good, "position": None, "heading": 0.5},  # ... with a position
        {**good, "heading": 100.0},  # degrees sent as radians
        {**good, "heading": "0.5"},
        {**good, "heading": True},
    ):
        assert _loc(gclient.post("/observations", json=bad)) == ["body", "heading"], bad
    r = gclient.post("/observations", json={"observations": [{**good, "heading": 0.5}, {**good, "heading": -7.0}]})
    assert _loc(r) == ["body", "observations", 1, "heading"]
    assert _loc(gclient.post("/observations", json={**good, "frame": "ROBOT"})) == ["body", "frame"]
    assert len(gclient.get("/observations?robot=h").json()["observations"]) == before  # nothing stored


def test_observations_keep_their_frame_and_heading(gclient: httpx.Client) -> None:
    row = {"robot_id": "keeper", "bearings": bearings_at(1.2, 3.4, 0.25), "position": {"x": 1.2, "y": 3.4}}
    assert gclient.post("/observations", json={**row, "frame": "robot", "heading": 0.25}).status_code == 202
    assert gclient.post("/observations", json={**row, "robot_id": "keeper2"}).status_code == 202
    (stored,) = gclient.get("/observations?robot=keeper").json()["observations"]
    assert (stored["frame"], stored["heading"]) == ("robot", 0.25)
    (plain,) = gclient.get("/observations?robot=keeper2").json()["observations"]
    assert (plain["frame"], plain["heading"]) == ("world", None)


def test_a_survey_without_positions_gives_no_geometric_part(tmp_path: Path) -> None:
    rows = survey(15)
    for row in rows:
        p = row.pop("position")
        row["cell"] = int(WORLD.cell_of([[p["x"], p["y"]]])[0])
    with (
        ThreadServer(settings_for(tmp_path / "b.db", graph={"enabled": False})) as srv,
        httpx.Client(base_url=srv.base_url) as c,
    ):
        assert c.post("/observations", json={"observations": rows}).status_code == 202
        trained = _ok(c.post("/models/train", json={}))
        assert trained["parts"] == ["cells", "robot_cells"] and trained["geometric"] is None
        assert "no geometric part" in trained["notes"]["geometric"]
        assert set(trained["accuracy"]) == set(trained["accuracy_robot"]) == set(wire.MEASURES)
        r = c.post("/localize", json={"bearings": bearings_at(*CENTRE_8), "metric": "geometric"})
        assert r.status_code == 409 and r.json()["detail"][0]["loc"] == ["body", "metric"]
        assert _ok(c.post("/localize", json={"bearings": bearings_at(*CENTRE_8, 2.0), "frame": "robot"}))["cell"] == 8


def test_a_robot_frame_survey_alone_trains_and_survives_a_restart(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "r.db", graph={"enabled": False})
    queries = [
        {"bearings": bearings_at(*CENTRE_8, -1.2), "frame": "robot"},
        {"bearings": bearings_at(*CENTRE_8, -1.2), "frame": "robot", "metric": "mahalanobis"},
        {"bearings": bearings_at(2.2, 0.6), "metric": "geometric"},
    ]
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url) as c:
        assert c.post("/observations", json={"observations": robot_survey(15)}).status_code == 202
        trained = _ok(c.post("/models/train", json={}))
        assert trained["parts"] == ["robot_cells", "geometric"]  # no world-frame survey: no world-frame cells
        r = c.post("/localize", json={"bearings": bearings_at(*CENTRE_8), "metric": "mahalanobis"})
        assert r.status_code == 409 and r.json()["detail"][0]["loc"] == ["body", "metric"]
        world_auto = _ok(c.post("/localize", json={"bearings": bearings_at(*CENTRE_8)}))
        assert world_auto["metric"] == "geometric" and world_auto["cell"] == 8
        before = c.post("/localize", json={"queries": queries}).content
        got = json.loads(before)["estimates"]
        assert [e["cell"] for e in got] == [8, 8, 3] and abs(float(wrap(got[0]["heading"] + 1.2))) < 0.02
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url) as c:  # the npz parts, read back
        assert c.post("/localize", json={"queries": queries}).content == before
