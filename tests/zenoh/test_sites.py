"""Sites over zenoh: each site's keys under ``bearloc/sites/{site}/``, on a real node and real sessions on loopback.

The service serves paper (the default site, also on the legacy keys) and the
lab of :mod:`tests.site_data` (five landmarks, one with unknown x/y), each
trained on its own survey.  Observations on a site's keys are stored in that
site alone and estimated on its keys; its queries are answered from its model;
a site added over REST is served at once; an unknown site or landmark is
refused with its reason.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import pytest
import zenoh

from client.local import free_port
from service import wire
from service.engine import Engine
from service.settings import ModelSettings
from tests.e2e.harness import ServiceThread
from tests.site_data import LAB_DOC, LAB_MODEL, by_id, lab_bearings, lab_survey, site_doc

from .conftest import DEADLINE_S, Service, ask, connect, err_json, make_settings, metric_value, ok_json, recv, wait_for

BLOCK = zenoh.CongestionControl.BLOCK
LAB = wire.site_prefix("lab")


def _lab_observations(n_per_cell: int, seed: int = 0) -> list[wire.Observation]:
    return [wire.Observation.model_validate(o) for o in lab_survey(n_per_cell, seed=seed)]


def _service(tmp_path: Path, **update: Any) -> Service:
    settings = make_settings(tmp_path / "bearloc.db", free_port(), graph=True)
    model = ModelSettings(**LAB_MODEL)
    return Service(settings.model_copy(update={"sites": [LAB_DOC], "model": model, **update}))


@pytest.fixture
def both(tmp_path: Path) -> Iterator[Service]:
    """paper and the lab, each trained on its own survey, the node started."""
    svc = _service(tmp_path)
    svc.train()
    lab = svc.sites.get("lab")
    lab.observe_many(_lab_observations(6))
    lab.train(wire.TrainRequest())
    svc.node.start()
    yield svc
    svc.close()


@pytest.fixture
def session(both: Service) -> Iterator[zenoh.Session]:
    with connect(both.port) as s:
        yield s


def _lab(svc: Service) -> Engine:
    return svc.sites.get("lab")


def _drops(svc: Service, reason: str) -> float:
    text = svc.sites.telemetry.render().decode()
    return metric_value(text, "bearloc_bad_samples_dropped_total", source="zenoh", reason=reason)


def _body(reply: zenoh.Reply) -> bytes:
    """The bytes of a successful reply (fails with the error body otherwise)."""
    assert reply.ok is not None, reply.err.payload.to_string() if reply.err else None
    return bytes(reply.ok.payload.to_bytes())


def _one(engine: Engine, q: wire.LocalizeQuery) -> bytes:
    """The engine's own answer to ``q``, as bytes."""
    (answer,) = engine.localize_json([q])
    assert isinstance(answer, bytes), answer
    return answer


def _publish(session: zenoh.Session, key: str, body: object) -> None:
    session.put(key, json.dumps(body), congestion_control=BLOCK)


# -- observations and estimates --------------------------------------------------------------


def test_observations_on_the_labs_keys_are_stored_in_the_lab_alone_and_estimated_there(
    both: Service, session: zenoh.Session
) -> None:
    lab, paper = _lab(both), both.engine
    lab_before, paper_before = lab.store.count_observations(), paper.store.count_observations()
    on_lab = session.declare_subscriber(wire.estimate_key("r1", LAB), zenoh.handlers.FifoChannel(100))
    on_legacy = session.declare_subscriber(wire.estimate_key("r1"), zenoh.handlers.FifoChannel(100))
    sent = lab_bearings(5, seed=21)
    for i, b in enumerate(sent):
        _publish(session, wire.observation_key("r1", LAB), {"bearings": b, "t": float(i)})
    got = [wire.Estimate.model_validate_json(recv(on_lab.handler, "a lab estimate").payload.to_bytes()) for _ in sent]
    assert [(e.robot_id, e.t) for e in got] == [("r1", float(i)) for i in range(5)]
    expected = [wire.Estimate.model_validate_json(_one(lab, wire.LocalizeQuery(bearings=b))) for b in sent]
    assert [e.cell for e in got] == [e.cell for e in expected] and all(
        e.cell is not None and 1 <= e.cell <= 96 for e in got
    )
    assert {e.model_version for e in got} == {lab.list_models().active}
    wait_for(lambda: lab.store.count_observations() == lab_before + 5, "the lab stores the five")
    assert paper.store.count_observations() == paper_before
    assert on_legacy.handler.try_recv() is None
    assert {r.robot_id for r in lab.robots().robots} >= {"r1"}
    assert "r1" not in {r.robot_id for r in paper.robots().robots}


def test_observations_by_landmark_id_are_stored_as_the_array_form(both: Service, session: zenoh.Session) -> None:
    lab = _lab(both)
    b = lab_bearings(1, seed=4)[0]
    _publish(session, wire.observation_key("arr", LAB), {"bearings": b, "t": 1.0})
    _publish(session, wire.observation_key("obj", LAB), {"observations": [{"bearings": by_id(b), "t": 1.0}]})
    stored = wait_for(lambda: _stored_by_robot(lab, ["arr", "obj"]), "both observations stored")
    assert stored["arr"] == stored["obj"]


def _stored_by_robot(engine: Engine, robots: list[str]) -> dict[str, list[float | None]] | None:
    rows = {r.robot_id: list(r.bearings) for r in engine.store.list_observations(limit=50)}
    got = {k: rows[k] for k in robots if k in rows}
    return got if len(got) == len(robots) else None


def test_an_unknown_landmark_is_a_counted_drop_and_the_rest_of_its_batch_is_kept(
    both: Service, session: zenoh.Session
) -> None:
    lab = _lab(both)
    before, stored = _drops(both, "unknown_landmark"), lab.store.count_observations()
    b = lab_bearings(2, seed=5)
    _publish(session, wire.observation_key("r1", LAB), {"bearings": {"tag-1": 0.1, "tag-9": 0.2}})
    batch = {"observations": [{"bearings": by_id(b[0])}, {"bearings": {"tag-9": 0.2}}, {"bearings": b[1]}]}
    _publish(session, wire.observation_key("r1", LAB), batch)
    wait_for(lambda: _drops(both, "unknown_landmark") == before + 2, "two unknown_landmark drops")
    wait_for(lambda: lab.store.count_observations() == stored + 2, "the batch's two good ones stored")


def test_an_unknown_sites_observation_is_a_counted_drop(both: Service, session: zenoh.Session) -> None:
    before = _drops(both, "unknown_site")
    counts = [e.store.count_observations() for e in both.sites]
    _publish(session, wire.observation_key("r1", wire.site_prefix("nope")), {"bearings": [0.1] * 4})
    _publish(session, wire.observation_key("r1", wire.site_prefix("nope")), {"observations": [{"bearings": [0.1]}]})
    wait_for(lambda: _drops(both, "unknown_site") == before + 2, "two unknown_site drops")
    assert [e.store.count_observations() for e in both.sites] == counts


def test_a_key_under_sites_of_another_depth_is_a_bad_key(both: Service, session: zenoh.Session) -> None:
    before = _drops(both, "bad_key")
    _publish(session, "bearloc/sites/robot/r1/observation", {"bearings": [0.1] * 4})
    _publish(session, "bearloc/sites/lab/x/robot/r1/observation", {"bearings": [0.1] * 5})
    wait_for(lambda: _drops(both, "bad_key") == before + 2, "two bad_key drops")


# -- queries -------------------------------------------------------------------------------


def test_localize_on_the_labs_key_is_answered_from_the_labs_model(both: Service, session: zenoh.Session) -> None:
    lab = _lab(both)
    queries = [wire.LocalizeQuery(bearings=b) for b in lab_bearings(4, seed=6)]
    for q in queries:
        reply = ask(session, wire.localize_key(LAB), q.model_dump_json())
        assert reply.ok is not None and str(reply.ok.key_expr) == wire.localize_key(LAB)
        assert _body(reply) == _one(lab, q)
        assert _body(ask(session, wire.localize_key(LAB), json.dumps({"bearings": by_id(q.bearings)}))) \
            == _one(lab, q)  # fmt: skip
    batch = wire.LocalizeBatch(queries=queries)
    body = ok_json(ask(session, wire.localize_key(LAB), batch.model_dump_json()))
    assert isinstance(body, dict)
    mixed = {"queries": [{"bearings": by_id(q.bearings) if i % 2 else q.bearings} for i, q in enumerate(queries)]}
    assert ok_json(ask(session, wire.localize_key(LAB), json.dumps(mixed))) == body
    assert [e["cell"] for e in body["estimates"]] == [json.loads(_one(lab, q))["cell"] for q in queries]
    # the default site on the legacy key and on its own, with its four landmarks
    paper_q = wire.LocalizeQuery(bearings=[0.5, 1.0, -1.0, -0.5])
    legacy = _body(ask(session, wire.localize_key(), paper_q.model_dump_json()))
    assert legacy == _one(both.engine, paper_q)
    own = ask(session, wire.localize_key(wire.site_prefix("paper")), paper_q.model_dump_json())
    assert _body(own) == legacy
    wrong = err_json(ask(session, wire.localize_key(LAB), paper_q.model_dump_json()))
    assert wrong.status == 422 and wrong.field == "bearings" and "5" in wrong.error


def test_models_and_distance_on_the_labs_keys(both: Service, session: zenoh.Session) -> None:
    lab = _lab(both)
    models = wire.ModelList.model_validate(ok_json(ask(session, f"{LAB}/models")))
    assert models == lab.list_models() and models != both.engine.list_models()
    a, b = lab_bearings(2, seed=9)
    arrays = ok_json(ask(session, f"{LAB}/distance", json.dumps({"a": a, "b": b})))
    assert arrays == ok_json(ask(session, f"{LAB}/distance", json.dumps({"a": by_id(a), "b": by_id(b)})))
    assert arrays == json.loads(lab.distance(wire.DistanceQuery(a=a, b=b)).model_dump_json())


def test_an_unknown_landmark_in_a_query_is_a_422_naming_it(both: Service, session: zenoh.Session) -> None:
    bad = {"tag-1": 0.1, "tag-9": 0.2}
    err = err_json(ask(session, wire.localize_key(LAB), json.dumps({"bearings": bad})))
    assert (err.status, err.field) == (422, "bearings.tag-9") and "has no landmark 'tag-9'" in err.error
    batch = {"queries": [{"bearings": [0.1] * 5}, {"bearings": bad}]}
    err = err_json(ask(session, wire.localize_key(LAB), json.dumps(batch)))
    assert (err.status, err.field) == (422, "queries.1.bearings.tag-9"), err
    err = err_json(ask(session, f"{LAB}/distance", json.dumps({"a": bad, "b": [0.1] * 5})))
    assert (err.status, err.field) == (422, "a.tag-9"), err


@pytest.mark.parametrize("name", ["localize", "distance", "models"])
def test_an_unknown_sites_query_is_a_404_reply_err(both: Service, session: zenoh.Session, name: str) -> None:
    body = json.dumps({"bearings": [0.1] * 4, "a": [0.1], "b": [0.1]})
    err = err_json(ask(session, f"{wire.site_prefix('nope')}/{name}", body))
    assert (err.status, err.field) == (404, "site") and "unknown site 'nope'" in err.error, err


def test_a_wildcard_get_on_one_site_gets_each_answer_on_that_sites_own_key(
    both: Service, session: zenoh.Session
) -> None:
    """``get bearloc/sites/lab/*`` reaches the lab's localize, distance and models, as ``get bearloc/*`` reaches the
    default site's: each answer on its queryable's key for the lab (distance refuses the localize body)."""
    lab = _lab(both)
    q = wire.LocalizeQuery(bearings=lab_bearings(1, seed=13)[0])
    replies = list(session.get(f"{LAB}/*", payload=q.model_dump_json(), timeout=DEADLINE_S))
    answers = {str(r.ok.key_expr): bytes(r.ok.payload.to_bytes()) for r in replies if r.ok is not None}
    assert set(answers) == {wire.localize_key(LAB), f"{LAB}/models"}, replies
    assert answers[wire.localize_key(LAB)] == _one(lab, q)
    assert wire.ModelList.model_validate_json(answers[f"{LAB}/models"]) == lab.list_models()
    assert sum(r.err is not None for r in replies) == 1
    for every in (wire.site_prefix("*") + "/models", wire.site_prefix("la$*") + "/models"):
        (refused,) = list(session.get(every, timeout=DEADLINE_S))
        assert (err_json(refused).field, err_json(refused).status) == ("site", 404), every


def test_a_robots_liveliness_token_on_a_sites_key_marks_it_alive_there(both: Service) -> None:
    lab = _lab(both)
    with connect(both.port) as robot:
        token = robot.liveliness().declare_token(wire.robot_liveliness_key("rover-1", LAB))
        wait_for(lambda: any(r.robot_id == "rover-1" and r.alive for r in lab.robots().robots), "rover-1 alive")
        assert "rover-1" not in {r.robot_id for r in both.engine.robots().robots}
        token.undeclare()
        wait_for(lambda: not any(r.alive for r in lab.robots().robots if r.robot_id == "rover-1"), "rover-1 gone")


# -- the default site and sites added later ---------------------------------------------------


def test_the_legacy_keys_act_on_default_site(tmp_path: Path) -> None:
    svc = _service(tmp_path, default_site="lab")
    try:
        lab = svc.sites.default
        assert lab.site.id == "lab"
        lab.observe_many(_lab_observations(6))
        lab.train(wire.TrainRequest())
        svc.node.start()
        with connect(svc.port) as s:
            q = wire.LocalizeQuery(bearings=lab_bearings(1)[0])
            assert _body(ask(s, wire.localize_key(), q.model_dump_json())) == _one(lab, q)
            before = lab.store.count_observations()
            _publish(s, wire.observation_key("r1"), {"bearings": by_id(q.bearings)})
            wait_for(lambda: lab.store.count_observations() == before + 1, "stored in the lab")
    finally:
        svc.close()


def test_a_site_added_over_rest_is_served_over_zenoh_at_once(tmp_path: Path) -> None:
    with (
        ServiceThread(tmp_path / "bearloc.db") as srv,
        httpx.Client(base_url=srv.url, timeout=30) as c,
        connect(srv.zenoh_port) as s,
    ):
        prefix = wire.site_prefix("lab2")
        assert err_json(ask(s, f"{prefix}/models")).status == 404
        assert c.post("/sites", json=site_doc("lab2")).status_code == 201
        assert ok_json(ask(s, f"{prefix}/models")) == {"models": [], "active": None}  # no wait: at once
        err = err_json(ask(s, wire.localize_key(prefix), json.dumps({"bearings": [0.1] * 5})))
        assert err.status == 409  # no model yet: the lab2's engine answered
        _publish(s, wire.observation_key("r9", prefix), {"bearings": by_id(lab_bearings(1)[0])})
        wait_for(lambda: c.get("/sites/lab2/observations").json()["observations"], "stored in lab2")
        assert c.get("/observations").json()["observations"] == []
        assert c.delete("/sites/lab2", params={"purge": "true"}).status_code == 204
        for name in ("models", "localize"):  # gone at once: its keys are refused, the default site's answered
            assert err_json(ask(s, f"{prefix}/{name}", json.dumps({"bearings": [0.1] * 5}))).status == 404
        assert err_json(ask(s, wire.localize_key(), json.dumps({"bearings": [0.1] * 4}))).status == 409


# -- one site's failure --------------------------------------------------------------------


def test_a_sites_store_failure_in_a_batch_loses_no_other_sites_observations(
    both: Service, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The ingest worker takes samples of several sites in one batch; one site's store failing (counted
    ``store_failed``) must not keep the others' from being stored."""

    def broken(*args: object, **kwargs: object) -> None:
        raise RuntimeError("the lab's disk is gone")

    monkeypatch.setattr(_lab(both), "observe_many", broken)
    paper_before = both.store.count_observations()
    failed_before = _drops(both, "store_failed")
    samples = [
        _sample(wire.observation_key("r1", LAB), {"bearings": lab_bearings(1)[0]}),
        _sample(wire.observation_key("r1"), {"bearings": [0.5, 1.0, -1.0, -0.5]}),
        _sample(wire.observation_key("r2", wire.site_prefix("paper")), {"bearings": [0.5, 1.0, -1.0, -0.4]}),
    ]
    both.node.ingest.store_batch(samples)  # type: ignore[arg-type]
    assert both.store.count_observations() == paper_before + 2
    assert _drops(both, "store_failed") == failed_before + 1


def _sample(key: str, body: object) -> SimpleNamespace:
    """What the ingest worker reads of a zenoh sample: its key and its payload's bytes."""
    data = json.dumps(body).encode()
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: data))
