"""The geodesic graph learns from walks only (issue 20 item 7, "no silent bad answers").

400 labelled survey points posted in random order used to give a graph whose
``/distance`` answers were 1.7 times too long.  The walk metric learns from
consecutive observations, so each robot's stream must now pass the walk test
(:mod:`service.core.graph_walk_check`); a stream that fails -- an unordered
survey, robots interleaved under one id without ``t``, a robot standing still
-- is left out, the train answer's ``notes`` and the report say why, and with
no walk left ``/distance`` answers 409 with that reason.  A real walk keeps its
graph and its distances.  Real uvicorn servers on loopback ports over real
SQLite files, the paper room.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.core.walk import random_walk
from service.core.world import noisy_bearings, paper_world
from tests.api.servers import ThreadServer, settings_for, survey, walk

WORLD = paper_world()
NOISE = float(np.deg2rad(1.0))


def labelled(xy: np.ndarray, robot: str, *, seed: int, timed: bool) -> list[dict[str, Any]]:
    """Observations (JSON dicts) at positions ``xy (n, 2)`` with their true position, 1 degree of noise."""
    rng = np.random.default_rng(seed)
    b = noisy_bearings(WORLD, xy, NOISE, rng)
    rows = []
    for i, (p, v) in enumerate(zip(xy, b, strict=True)):
        row: dict[str, Any] = {"robot_id": robot, "bearings": list(map(float, v))}
        row["position"] = {"x": float(p[0]), "y": float(p[1])}
        if timed:
            row["t"] = float(i)
        rows.append(row)
    return rows


def shuffled_survey(n: int = 400, seed: int = 0) -> list[dict[str, Any]]:
    """``n`` labelled points at random spots of the room, in random order, without ``t``."""
    rng = np.random.default_rng(seed)
    xy, _ = WORLD.random_positions(-(-n // WORLD.n_cells), rng)
    xy = xy[rng.permutation(len(xy))][:n]
    return labelled(xy, "surveyor", seed=seed, timed=False)


def labelled_walk(n: int, robot: str = "walker", *, seed: int = 1, step: float = 0.1) -> list[dict[str, Any]]:
    """A surveying robot's walk: ``n`` steps of ``step`` metres with their true positions and ``t``."""
    return labelled(random_walk(WORLD, n, step, np.random.default_rng(seed)), robot, seed=seed + 100, timed=True)


def bearings_at(x: float, y: float) -> list[float]:
    """Noise-free bearings (radians) seen from ``(x, y)``."""
    return list(map(float, WORLD.bearings((x, y))))


def train(c: httpx.Client) -> dict[str, Any]:
    r = c.post("/models/train", json={})
    assert r.status_code == 200, r.text
    return dict(r.json())


def distance_409(c: httpx.Client) -> str:
    """The message of ``/distance``'s refusal (asserting it is a 409)."""
    r = c.post("/distance", json={"a": bearings_at(0.5, 0.5), "b": bearings_at(2.5, 4.5)})
    assert r.status_code == 409, r.text
    return str(r.json()["detail"][0]["msg"])


def test_a_survey_posted_in_random_order_gives_no_graph_and_distance_says_why(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 100, "max_observations": 400})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        assert c.post("/observations", json={"observations": shuffled_survey(400)}).status_code == 202
        trained = train(c)
        # the cells still train; the graph (and the SOM on it) do not
        assert trained["parts"] == ["cells", "robot_cells", "geometric"]
        why = trained["notes"]["graph"]
        assert "'surveyor'" in why and "not near neighbours" in why
        report = c.get(f"/models/{trained['version']}/report").json()
        assert report["graph"] == why and "surveyor" in report["graph_left_out"]
        msg = distance_409(c)
        assert "not near neighbours" in msg and "'surveyor'" in msg


def test_a_real_walk_keeps_its_graph_and_sensible_distances(tmp_path: Path) -> None:
    """Two surveying robots walking (0.1 m steps, with their positions and t), the way the simulated robots do."""
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 100, "max_observations": 800})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        rows = labelled_walk(400, "w1", seed=1) + labelled_walk(400, "w2", seed=2)
        c.post("/observations", json={"observations": rows})
        trained = train(c)
        assert trained["parts"] == ["cells", "robot_cells", "geometric", "graph", "som"]
        assert "graph" not in trained["notes"]
        for (ax, ay), (bx, by) in [((0.5, 0.5), (2.5, 4.5)), ((0.5, 1.0), (2.5, 1.5)), ((1.5, 0.5), (1.5, 4.5))]:
            r = c.post("/distance", json={"a": bearings_at(ax, ay), "b": bearings_at(bx, by)})
            assert r.status_code == 200, r.text
            answer = r.json()
            straight = math.hypot(bx - ax, by - ay)  # the room is convex: the geodesic is the straight line
            assert answer["unit"] == "m"
            assert 0.75 * straight < answer["distance"] < 1.3 * straight, (straight, answer["distance"])


def test_a_walk_with_a_shuffled_survey_builds_from_the_walk_alone_and_names_the_survey(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 100, "max_observations": 800})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        c.post("/observations", json={"observations": shuffled_survey(400) + walk(400)})
        trained = train(c)
        assert "graph" in trained["parts"]
        assert "left out of the graph: robot 'surveyor'" in trained["notes"]["graph"]
        report = c.get(f"/models/{trained['version']}/report").json()
        assert list(report["graph_left_out"]) == ["surveyor"] and "graph" not in report
        assert c.post("/distance", json={"a": bearings_at(0.5, 0.5), "b": bearings_at(2.5, 4.5)}).status_code == 200


def test_robots_interleaved_under_one_id_without_t_give_no_graph(tmp_path: Path) -> None:
    """Two surveying robots that both call themselves 'pair' and send no ``t``: their rows alternate."""
    a, b = labelled_walk(250, "pair", seed=1), labelled_walk(250, "pair", seed=2)
    rows = [{k: v for k, v in row.items() if k != "t"} for pair in zip(a, b, strict=True) for row in pair]
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 100, "max_observations": 800})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        c.post("/observations", json={"observations": rows})
        trained = train(c)
        assert trained["parts"] == ["cells", "robot_cells", "geometric"]
        assert "'pair'" in trained["notes"]["graph"] and "interleaved" in trained["notes"]["graph"]
        assert "interleaved" in distance_409(c)


def test_a_robot_standing_still_gives_no_graph(tmp_path: Path) -> None:
    """A survey too short for a graph of its own plus a robot that never moves: no graph, and the robot is named."""
    still = noisy_bearings(WORLD, np.tile((1.2, 2.3), (300, 1)), NOISE, np.random.default_rng(9))
    rows = [{"robot_id": "parked", "t": float(i), "bearings": list(map(float, v))} for i, v in enumerate(still)]
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 200, "max_observations": 800})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        c.post("/observations", json={"observations": survey(12) + rows})  # 180 survey rows < 200
        trained = train(c)
        assert trained["parts"] == ["cells", "robot_cells", "geometric"]
        why = trained["notes"]["graph"]
        assert "'parked'" in why and "does not move" in why and "'surveyor'" not in why
        assert "does not move" in distance_409(c)


def test_a_survey_next_to_a_walk_is_named_for_its_uneven_steps_and_evened_out(tmp_path: Path) -> None:
    """A survey posted cell after cell passes the walk test, but its steps are random hops across a 1 m cell
    next to a walk's 0.1 m steps: the train answer says so, and the walk metric rescales each stream's steps
    to the others' (without that, these distances came out 2.0-2.3 times the straight line)."""
    settings = settings_for(tmp_path / "db.sqlite", graph={"min_observations": 100, "max_observations": 400})
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=60) as c:
        c.post("/observations", json={"observations": survey(30) + walk(300)})
        trained = train(c)
        assert "graph" in trained["parts"]
        note = trained["notes"]["graph"]
        assert "steps differ in length" in note and "'surveyor'" in note and "'walker'" in note
        for (ax, ay), (bx, by) in [((0.5, 0.5), (2.5, 4.5)), ((0.5, 1.0), (2.5, 1.5)), ((1.5, 0.5), (1.5, 4.5))]:
            answer = c.post("/distance", json={"a": bearings_at(ax, ay), "b": bearings_at(bx, by)}).json()
            straight = math.hypot(bx - ax, by - ay)
            assert 0.7 * straight < answer["distance"] < 1.35 * straight, (straight, answer["distance"])
