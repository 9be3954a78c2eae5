"""Queryables bearloc/localize, bearloc/models, bearloc/distance over two real zenoh sessions on loopback."""

from __future__ import annotations

import json

import pytest
import zenoh

from service import wire

from .conftest import Service, ask, connect, err_json, metric_value, ok_json, survey

BEARINGS: list[float | None] = [-1.9, -1.0, 1.0, 1.9]
GOOD = {"bearings": BEARINGS}


def test_localize_answers_the_same_estimate_as_the_engine(trained: Service, client: zenoh.Session) -> None:
    reply = ask(client, wire.localize_key(), json.dumps({**GOOD, "robot_id": "r1"}))
    got = wire.Estimate.model_validate(ok_json(reply))
    assert got == trained.engine.localize(wire.LocalizeQuery(bearings=BEARINGS, robot_id="r1"))
    assert 1 <= got.cell <= 15
    assert sum(got.probabilities) == pytest.approx(1.0)
    assert got.model_version == trained.engine.list_models().active
    assert reply.ok is not None and str(reply.ok.encoding) == "application/json"


def test_localize_batch_answers_in_order(trained: Service, client: zenoh.Session) -> None:
    queries = [
        {"bearings": o.bearings, "metric": m} for o, m in zip(survey(1, seed=5)[:6], wire.MEASURES * 2, strict=True)
    ]
    got = wire.EstimateBatch.model_validate(ok_json(ask(client, wire.localize_key(), json.dumps({"queries": queries}))))
    assert got == trained.engine.localize_batch(wire.LocalizeBatch.model_validate({"queries": queries}))
    assert [e.metric for e in got.estimates] == list(wire.MEASURES * 2)


@pytest.mark.parametrize(
    ("body", "field", "needle"),
    [
        (b"{not json", None, "not JSON"),
        (None, None, "empty payload"),
        (json.dumps({"bearing": [0.1, 0.2, 0.3, 0.4]}), "bearings", "Field required"),
        (json.dumps({"bearings": [0.1, 0.2, 0.3]}), "bearings", "expected 4 bearings"),
        (json.dumps({"bearings": [400.0, 0.2, 0.3, 0.4]}), "bearings", "outside"),
        ('{"bearings": [NaN, 0.2, 0.3, 0.4]}', "bearings.0", "finite"),
        (json.dumps({"bearings": [None, None, None, None]}), "bearings", "at least one landmark"),
        (json.dumps({**GOOD, "metric": "cosine"}), "metric", "Input should be"),
        (json.dumps({"queries": [GOOD, {"bearings": [1.0]}]}), "queries.1.bearings", "expected 4 bearings"),
    ],
)
def test_localize_refuses_bad_input_with_the_reason(
    client: zenoh.Session, body: str | bytes | None, field: str | None, needle: str
) -> None:
    err = err_json(ask(client, wire.localize_key(), body))
    assert err.status == 422
    assert err.field == field
    assert needle in err.error


def test_localize_before_any_model_is_not_ready(service: Service) -> None:
    with connect(service.port) as session:
        err = err_json(ask(session, wire.localize_key(), json.dumps(GOOD)))
    assert err.status == 409
    assert "no model" in err.error


def test_models_lists_the_stored_versions(trained: Service, client: zenoh.Session) -> None:
    got = wire.ModelList.model_validate(ok_json(ask(client, wire.models_key())))
    assert got == trained.engine.list_models()
    assert got.active is not None and [m.version for m in got.models if m.active] == [got.active]


def test_distance_is_not_ready_without_a_graph(client: zenoh.Session) -> None:
    body = json.dumps({"a": GOOD["bearings"], "b": [-1.8, -1.1, 1.1, 1.8]})
    err = err_json(ask(client, wire.distance_key(), body))
    assert err.status == 409
    assert "graph" in err.error
    bad = err_json(ask(client, wire.distance_key(), json.dumps({"a": GOOD["bearings"]})))
    assert (bad.status, bad.field) == (422, "b")


def test_queries_are_counted_in_telemetry(trained: Service, client: zenoh.Session) -> None:
    ask(client, wire.localize_key(), json.dumps(GOOD))
    ask(client, wire.localize_key(), b"[")
    text = trained.engine.telemetry.render().decode()
    key = wire.localize_key()
    assert metric_value(text, "bearloc_zenoh_queries_total", key=key, ok="true") == 1
    assert metric_value(text, "bearloc_zenoh_queries_total", key=key, ok="false") == 1
