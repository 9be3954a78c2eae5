"""The SOM model part in the service: trained with the graph, persisted, restored, answered, rebuilt in the background.

Real engines on SQLite files in ``tmp_path`` and one real uvicorn server; the
data are unlabelled random walks (``service.core.walk``) seen through
``world.noisy_bearings``.  Waits use generous deadlines and fail only if the
thing never happens.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from numpy.typing import NDArray

from service import wire
from service.core.errors import NotReadyError
from service.core.walk import random_walk
from service.core.world import noisy_bearings, paper_world
from service.engine import Engine
from service.settings import Settings
from service.store import Store
from tests.answers import localize_all, localize_one
from tests.api.servers import ThreadServer, settings_for, survey

WORLD = paper_world()
DEADLINE_S = 60.0
#: small graphs and a small SOM so every training run takes well under a second
GRAPH = {"min_observations": 100, "max_observations": 400, "som_rows": 3, "som_cols": 3}


def walk_data(
    n: int, *, seed: int, step: float = 0.1, noise: float = 0.01
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(positions (n, 2) m, bearings (n, 4) rad)`` along one random walk."""
    rng = np.random.default_rng(seed)
    positions = random_walk(WORLD, n, step, rng)
    return positions, noisy_bearings(WORLD, positions, noise, rng)


def observations(
    X: NDArray[np.float64], *, robot: str = "walker", positions: NDArray[np.float64] | None = None, every: int = 1
) -> list[wire.Observation]:
    """One observation per row of ``X``; rows ``0, every, 2*every...`` carry their true position when given."""
    out = []
    for i, row in enumerate(X):
        pos = None
        if positions is not None and i % every == 0:
            pos = wire.Position(x=float(positions[i, 0]), y=float(positions[i, 1]))
        out.append(wire.Observation(robot_id=robot, t=float(i), bearings=[float(b) for b in row], position=pos))
    return out


@contextmanager
def running_engine(settings: Settings) -> Iterator[Engine]:
    """A started engine over the settings' store, closed (with its store) afterwards."""
    store = Store(settings.store.path)
    engine = Engine(store, settings)
    engine.start()
    try:
        yield engine
    finally:
        engine.close()
        store.close()


def model_events(engine: Engine) -> list[wire.ModelInfo]:
    """A list that collects every "model" event of ``engine`` (activations)."""
    seen: list[wire.ModelInfo] = []
    engine.add_listener(lambda kind, msg: seen.append(msg) if kind == "model" else None)  # type: ignore[func-returns-value,arg-type]
    return seen


def wait_until(what: str, ok: Any) -> None:
    """Poll ``ok()`` until true; fail after the deadline."""
    end = time.monotonic() + DEADLINE_S
    while not ok():
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(0.02)


def purity(neurons: NDArray[np.int64], positions: NDArray[np.float64]) -> float:
    """Share of rows whose neuron's most common true cell is their own."""
    cells = WORLD.cell_of(positions)
    return sum(int(np.bincount(cells[neurons == k]).max()) for k in np.unique(neurons)) / len(neurons)


def test_unlabelled_walk_gets_a_som_model_and_rebuilds_in_the_background_while_queries_go_on(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={**GRAPH, "rebuild_every": 300})
    positions, X = walk_data(600, seed=11)
    obs = observations(X)
    with running_engine(settings) as engine:
        events = model_events(engine)
        for s in range(0, 300, 50):  # nobody calls train: the 300th observation starts the first run
            engine.observe_many(obs[s : s + 50])
        wait_until("a first version", lambda: engine.snapshot is not None and not engine.retraining)
        first = engine.list_models()
        assert [m.version for m in first.models] == [1] and first.active == 1
        assert first.models[0].parts == ["graph", "som"]  # no labels: no cell model
        est = localize_one(engine, wire.LocalizeQuery(bearings=obs[10].bearings))
        assert est.neuron is not None and 1 <= est.neuron <= 9
        assert est.neuron_probabilities is not None and len(est.neuron_probabilities) == 9
        assert abs(sum(est.neuron_probabilities) - 1.0) < 1e-9
        assert est.neuron == int(np.argmax(est.neuron_probabilities)) + 1
        assert (est.cell, est.probabilities, est.position) == (None, None, None)  # nothing maps neurons to the room
        assert est.metric == "mahalanobis" and est.model_version == 1
        som_only = [wire.LocalizeQuery(bearings=o.bearings) for o in obs[:5]]
        dumped = [e.model_dump_json().encode() for e in localize_all(engine, som_only)]
        assert engine.localize_json(som_only) == dumped  # the serialised answers of a SOM-only model

        # queries keep answering (from version 1) while version 2 is trained in the background
        answers: list[wire.Estimate] = []
        errors: list[BaseException] = []
        during: list[int] = []
        stop = threading.Event()
        query_rows = X[::37]

        def ask() -> None:
            while not stop.is_set():
                try:
                    busy = engine.retraining
                    batch = localize_all(engine, [wire.LocalizeQuery(bearings=list(r)) for r in query_rows])
                    answers.extend(batch)
                    answers.append(
                        localize_one(engine, wire.LocalizeQuery(bearings=list(query_rows[0]), metric="euclidean"))
                    )
                    if busy and engine.retraining:
                        during.append(batch[0].model_version)
                except BaseException as exc:  # every failure is a test failure
                    errors.append(exc)

        asker = threading.Thread(target=ask)
        asker.start()
        try:
            for s in range(300, 600, 50):
                engine.observe_many(obs[s : s + 50])
            wait_until("version 2 active", lambda: engine.list_models().active == 2 and not engine.retraining)
        finally:
            stop.set()
            asker.join()
        assert errors == []
        assert during and set(during) == {1}  # answered from the old snapshot until the swap
        assert {a.model_version for a in answers} <= {1, 2} and all(a.neuron is not None for a in answers)
        assert [e.version for e in events] == [1, 2]
        report = engine.report(2)
        assert report["parts"] == ["graph", "som"] and report["watermark"] == 600
        assert report["som"]["n_neurons"] == 9 and report["som"]["calibrated"] is False
        assert localize_one(engine, wire.LocalizeQuery(bearings=obs[0].bearings)).model_version == 2

        # the unsupervised cells are places on the ground: most rows of a neuron lie in one world cell
        snap = engine.snapshot
        assert snap is not None and snap.som is not None
        neurons = snap.som.som.labels_
        graph_rows = slice(600 - len(neurons), 600)  # the newest max_observations rows, in time order
        assert purity(neurons, positions[graph_rows]) > 0.5


def test_som_model_is_restored_exactly_after_a_restart(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph=GRAPH)
    _, X = walk_data(300, seed=5)
    _, Q = walk_data(20, seed=6)
    queries = [wire.LocalizeQuery(bearings=list(q), metric="naive_bayes") for q in Q]
    with running_engine(settings) as engine:
        engine.observe_many(observations(X))
        trained = engine.train(wire.TrainRequest())
        assert trained.parts == ["graph", "som"] and trained.n_observations == 0
        before = localize_all(engine, queries)
        info = engine.som_info(trained.version)
    with running_engine(settings) as engine:
        snap = engine.snapshot
        assert snap is not None and snap.som is not None and snap.parts == ["graph", "som"]
        after = localize_all(engine, queries)
        assert after == before  # same neuron probabilities to the last bit, same unknown flags
        assert engine.som_info(trained.version) == info
    assert info.n_neurons == 9 and (info.rows, info.cols) == (3, 3)
    assert sum(n.n_observations for n in info.neurons) == 300
    assert all(n.centroid is None and n.cell is None for n in info.neurons) and info.purity is None


def test_a_few_surveyed_positions_calibrate_the_som_to_cells_and_positions(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={**GRAPH, "som_rows": 5, "som_cols": 3})
    positions, X = walk_data(400, seed=21)
    with running_engine(settings) as engine:
        # every 10th row carries its position: 40 labelled rows, too few for any cell's min_samples
        engine.observe_many(observations(X, positions=positions, every=10))
        trained = engine.train(wire.TrainRequest())
        assert trained.parts == ["graph", "som"]
        info = engine.som_info(trained.version)
        assert info.calibrated and info.purity is not None
        truth, Q = walk_data(200, seed=22)
        est = localize_all(engine, [wire.LocalizeQuery(bearings=list(q)) for q in Q])
        assert all(e.cell is not None and e.position is not None and e.probabilities is not None for e in est)
        assert all(abs(sum(e.probabilities or []) - 1.0) < 1e-9 for e in est)
        error = np.array(
            [np.hypot(e.position.x - x, e.position.y - y) for e, (x, y) in zip(est, truth, strict=True) if e.position]
        )
        hits = np.mean([e.cell == c for e, c in zip(est, WORLD.cell_of(truth), strict=True)])
        # room 3 x 5 m: a guess at the centre would be about 1.5 m off; 5 % of the rows calibrate much better
        assert np.median(error) < 0.8 and hits > 0.4


def test_cell_model_answers_carry_the_neuron_too(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph=GRAPH)
    with running_engine(settings) as engine:
        engine.observe_many([wire.Observation(**o) for o in survey(15)])  # type: ignore[arg-type]
        trained = engine.train(wire.TrainRequest())
        assert trained.parts == ["cells", "robot_cells", "geometric", "graph", "som"]
        q = survey(1, seed=9)[0]["bearings"]
        for metric in ("auto", *wire.MEASURES):
            est = localize_one(engine, wire.LocalizeQuery(bearings=q, metric=metric))  # type: ignore[arg-type]
            assert est.cell is not None and est.neuron is not None and est.neuron_probabilities is not None
            snap = engine.snapshot
            assert snap is not None and snap.som is not None
            # the same measure as the cell estimate (a geometric one: the neurons' Mahalanobis measure)
            som_metric = est.metric if est.metric in wire.MEASURES else "mahalanobis"
            P, _ = snap.som.neuron_proba(np.asarray([q]), som_metric, settings.model.unknown_level)
            # the compiled locator's posterior: the numpy reference path's up to rounding, the same best neuron
            np.testing.assert_allclose(est.neuron_probabilities, P[0], rtol=1e-9, atol=1e-300)
            assert est.neuron == int(np.argmax(P[0])) + 1
            three = [wire.LocalizeQuery(bearings=q, metric=metric)] * 3  # type: ignore[arg-type]
            assert engine.localize_json(three) == [e.model_dump_json().encode() for e in localize_all(engine, three)]
        assert engine.som_info(trained.version).calibrated  # survey rows are labelled


def test_a_robot_frame_geometric_answer_carries_the_neuron_of_its_world_bearings(tmp_path: Path) -> None:
    """The SOM is trained on world-frame bearings: a robot-frame query answered by ``geometric`` gets the neuron
    columns of its bearings turned by the estimated heading (the world-frame query's best neuron at that spot); a
    robot-frame query answered by a cell measure (heading-invariant features, no heading) gets none."""
    settings = settings_for(tmp_path / "db.sqlite", graph=GRAPH)
    with running_engine(settings) as engine:
        engine.observe_many([wire.Observation(**o) for o in survey(15)])  # type: ignore[arg-type]
        trained = engine.train(wire.TrainRequest())
        assert {"geometric", "som"} <= set(trained.parts)
        for (x, y), heading in (((0.7, 1.3), 2.0), ((2.2, 3.9), -2.9), ((1.5, 0.4), 0.3)):
            world = WORLD.bearings([[x, y]])[0]
            robot = np.mod(world - heading + np.pi, 2 * np.pi) - np.pi
            at_world = localize_one(engine, wire.LocalizeQuery(bearings=world.tolist(), metric="geometric"))
            at_robot = localize_one(
                engine, wire.LocalizeQuery(bearings=robot.tolist(), metric="geometric", frame="robot")
            )
            assert at_robot.heading is not None and at_robot.heading_std is not None
            assert abs(np.angle(np.exp(1j * (at_robot.heading - heading)))) < 3 * at_robot.heading_std
            assert at_robot.neuron_probabilities is not None and at_robot.neuron == at_world.neuron
            # exactly the world-frame columns of its bearings turned by the estimated heading
            turned = np.mod(robot + at_robot.heading + np.pi, 2 * np.pi) - np.pi
            at_turned = localize_one(engine, wire.LocalizeQuery(bearings=turned.tolist(), metric="geometric"))
            assert at_turned.neuron_probabilities is not None and at_turned.neuron == at_robot.neuron
            np.testing.assert_allclose(at_robot.neuron_probabilities, at_turned.neuron_probabilities, rtol=1e-9)
            by_cells = localize_one(
                engine, wire.LocalizeQuery(bearings=robot.tolist(), metric="mahalanobis", frame="robot")
            )
            assert by_cells.neuron is None and by_cells.neuron_probabilities is None and by_cells.cell is not None


def test_no_som_when_disabled_and_409_without_labels(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={**GRAPH, "som": False})
    _, X = walk_data(200, seed=2)
    with running_engine(settings) as engine:
        engine.observe_many(observations(X))
        with pytest.raises(NotReadyError, match="SOM disabled"):
            engine.train(wire.TrainRequest())
        engine.observe_many([wire.Observation(**o) for o in survey(15)])  # type: ignore[arg-type]
        trained = engine.train(wire.TrainRequest())
        assert trained.parts == ["cells", "robot_cells", "geometric", "graph"]
        est = localize_one(engine, wire.LocalizeQuery(bearings=list(X[0])))
        assert est.neuron is None and est.neuron_probabilities is None
        assert engine.report(trained.version)["som"] == {"note": "SOM disabled in settings (graph.som=false)"}


def test_rest_som_route_and_background_som_model(tmp_path: Path) -> None:
    settings = settings_for(tmp_path / "db.sqlite", graph={**GRAPH, "rebuild_every": 200})
    _, X = walk_data(200, seed=8)
    body = {"observations": [o.model_dump(mode="json", exclude_none=True) for o in observations(X)]}
    with ThreadServer(settings) as srv, httpx.Client(base_url=srv.base_url, timeout=30.0) as c:
        assert c.get("/models/1/som").status_code == 404
        assert c.post("/observations", json=body).status_code == 202
        wait_until("a background version", lambda: c.get("/models").json()["active"] == 1)
        som = c.get("/models/1/som").json()
        assert (som["version"], som["n_neurons"], som["rows"], som["cols"]) == (1, 9, 3, 3)
        assert [n["neuron"] for n in som["neurons"]] == list(range(1, 10))
        assert sum(n["n_observations"] for n in som["neurons"]) == 200
        est = c.post("/localize", json={"bearings": list(map(float, X[3]))}).json()
        assert est["cell"] is None and est["position"] is None and est["probabilities"] is None
        assert 1 <= est["neuron"] <= 9 and len(est["neuron_probabilities"]) == 9
        report = c.get("/models/1/report").json()
        assert report["parts"] == ["graph", "som"] and report["som"]["n_neurons"] == 9
        assert c.get("/models/2/som").status_code == 404
        assert c.get("/readyz").json()["ready"] is True
