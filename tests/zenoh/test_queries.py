"""Queryables bearloc/localize, bearloc/models, bearloc/distance over two real zenoh sessions on loopback."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import NoReturn

import pytest
import zenoh

from service import wire, zenoh_node
from service.core.errors import BearlocError
from service.engine import Engine
from service.zenoh_node import LOCALIZE_COALESCE
from tests.answers import localize_all, localize_one

from .conftest import (
    DEADLINE_S,
    Service,
    ask,
    connect,
    err_json,
    free_port,
    make_settings,
    metric_value,
    ok_json,
    survey,
    wait_for,
    walk,
)

BEARINGS: list[float | None] = [-1.9, -1.0, 1.0, 1.9]
GOOD = {"bearings": BEARINGS}


def test_localize_answers_the_same_estimate_as_the_engine(trained: Service, client: zenoh.Session) -> None:
    reply = ask(client, wire.localize_key(), json.dumps({**GOOD, "robot_id": "r1"}))
    got = wire.Estimate.model_validate(ok_json(reply))
    assert got == localize_one(trained.engine, wire.LocalizeQuery(bearings=BEARINGS, robot_id="r1"))
    assert 1 <= got.cell <= 15
    assert sum(got.probabilities) == pytest.approx(1.0)
    assert got.model_version == trained.engine.list_models().active
    assert reply.ok is not None and str(reply.ok.encoding) == "application/json"


def test_localize_batch_answers_in_order(trained: Service, client: zenoh.Session) -> None:
    queries = [
        {"bearings": o.bearings, "metric": m} for o, m in zip(survey(1, seed=5)[:6], wire.MEASURES * 2, strict=True)
    ]
    got = wire.EstimateBatch.model_validate(ok_json(ask(client, wire.localize_key(), json.dumps({"queries": queries}))))
    assert got.estimates == localize_all(
        trained.engine, wire.LocalizeBatch.model_validate({"queries": queries}).queries
    )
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


@pytest.mark.parametrize("poll_us", [0, 100_000], ids=["blocking", "polling-100ms"])
def test_query_workers_answer_whether_they_poll_or_block(tmp_path: Path, poll_us: int) -> None:
    """``zenoh.query_poll_us`` 0 blocks at once; a long window polls through the gaps between these queries."""
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port(), query_poll_us=poll_us))
    svc.train()
    svc.node.start()
    try:
        with connect(svc.port) as session:
            for bearings in ([-1.9, -1.0, 1.0, 1.9], [-1.8, -1.1, 0.9, 2.0]):
                got = wire.Estimate.model_validate(
                    ok_json(ask(session, wire.localize_key(), json.dumps({"bearings": bearings})))
                )
                assert got == localize_one(svc.engine, wire.LocalizeQuery(bearings=bearings))
            listed = wire.ModelList.model_validate(ok_json(ask(session, wire.models_key())))
            assert listed.active == svc.engine.list_models().active
    finally:
        svc.close()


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


def test_distance_answers_once_a_graph_model_exists(tmp_path: Path) -> None:
    svc = Service(make_settings(tmp_path / "bearloc.db", free_port(), graph=True))
    try:
        svc.node.start()
        walked = walk(300)
        with connect(svc.port) as session:
            query = {"a": walked[0].bearings, "b": walked[60].bearings}
            before = err_json(ask(session, wire.distance_key(), json.dumps(query)))
            assert before.status == 409
            svc.engine.observe_many(walked)
            assert "graph" in svc.engine.train(wire.TrainRequest()).parts
            got = wire.DistanceAnswer.model_validate(ok_json(ask(session, wire.distance_key(), json.dumps(query))))
        assert got == svc.engine.distance(wire.DistanceQuery.model_validate(query))
        assert got.distance > 0 and len(got.path) >= 2
    finally:
        svc.close()


def _wait_for_counts(engine: Engine, key: str, ok: int, failed: int) -> None:
    """Until the metrics count ``ok`` and ``failed`` queries on ``key`` (a group is counted after its replies)."""

    def counts() -> tuple[float, float]:
        text = engine.telemetry.render().decode()
        name = "bearloc_zenoh_queries_total"
        return metric_value(text, name, key=key, ok="true"), metric_value(text, name, key=key, ok="false")

    wait_for(lambda: counts() == (ok, failed), f"{key} counted {ok} ok and {failed} failed (got {counts()})")
    time.sleep(0.05)
    assert counts() == (ok, failed)  # and no more


def test_queries_are_counted_in_telemetry(trained: Service, client: zenoh.Session) -> None:
    ask(client, wire.localize_key(), json.dumps(GOOD))
    ask(client, wire.localize_key(), b"[")
    _wait_for_counts(trained.engine, wire.localize_key(), ok=1, failed=1)


BAD_IN_GROUP = {3: json.dumps({"bearings": [0.1]}), 5: "{"}


def _hold_then_pile_up(
    engine: Engine, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch, bodies: list[str]
) -> tuple[list[list[zenoh.Reply]], list[int]]:
    """Hold the localize worker on a first query, queue ``bodies`` behind it, release; their replies and group sizes.

    The first query, answered alone, waits on a gate in ``engine.localize_json``,
    so every later query piles up in the worker's channel; a ``bearloc/models``
    query answered afterwards proves they have all arrived (one link, in order).
    The group sizes are those of the worker's later ``engine.localize_json`` calls.
    """
    gate, first_in = threading.Event(), threading.Event()
    real = engine.localize_json
    group_sizes: list[int] = []

    def spy(queries: list[wire.LocalizeQuery]) -> list[bytes | BearlocError]:
        if not first_in.is_set():
            first_in.set()
            gate.wait(DEADLINE_S)  # hold the worker so the next queries pile up in its channel
        else:
            group_sizes.append(len(queries))
        return real(queries)

    monkeypatch.setattr(engine, "localize_json", spy)
    first = client.get(wire.localize_key(), payload=json.dumps(GOOD), timeout=DEADLINE_S)
    assert first_in.wait(DEADLINE_S)
    pending = [client.get(wire.localize_key(), payload=b, timeout=DEADLINE_S) for b in bodies]
    ask(client, wire.models_key())
    gate.set()
    assert len(list(first)) == 1
    return [list(h) for h in pending], group_sizes


def _bodies(n: int) -> list[str]:
    return [json.dumps({"bearings": o.bearings, "robot_id": f"r{i}"}) for i, o in enumerate(survey(2, seed=8)[:n])]


BAD_IN_GROUP = {3: json.dumps({"bearings": [0.1]}), 5: "{", 7: json.dumps({"bearings": [0.1] * 5})}


@pytest.mark.parametrize("with_bad", [False, True], ids=["all-valid", "three-bad"])
@pytest.mark.parametrize("n", [8, LOCALIZE_COALESCE + 6], ids=["one-group", "two-groups"])
def test_waiting_queries_are_scored_together_each_with_exactly_its_own_answer(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch, with_bad: bool, n: int
) -> None:
    bodies = (_bodies(30) * 3)[:n]
    if with_bad:
        for i, body in BAD_IN_GROUP.items():
            bodies[i] = body
    replies, group_sizes = _hold_then_pile_up(trained.engine, client, monkeypatch, bodies)
    assert all(len(r) == 1 for r in replies)
    for i, (body, (reply,)) in enumerate(zip(bodies, replies, strict=True)):
        if with_bad and i in (3, 7):  # wrong lengths: refused by the engine, each alone
            assert (err_json(reply).field, err_json(reply).status) == ("bearings", 422)
        elif with_bad and i == 5:
            assert "not JSON" in err_json(reply).error
        else:  # scored among the others, yet bit for bit the engine's answer to it alone
            expected = localize_one(trained.engine, wire.LocalizeQuery.model_validate_json(body))
            assert ok_json(reply) == expected.model_dump()
    # one scoring call per group the worker took (at most LOCALIZE_COALESCE), holding every parseable query
    assert sum(group_sizes) == n - int(with_bad) and max(group_sizes) <= LOCALIZE_COALESCE
    assert len(group_sizes) == (1 if n <= LOCALIZE_COALESCE else 2)
    failed = 3 if with_bad else 0
    _wait_for_counts(trained.engine, wire.localize_key(), ok=1 + n - failed, failed=failed)


UNREADABLE = [
    b'{"queries": ' + b"[" * 50_000 + b"]" * 50_000 + b"}",  # nested past json.loads' recursion limit
    b'{"queries": [{"bearings": [' + b"1" * 5000 + b", 1, 1, 1]}]}",  # an integer past the 4300-digit limit
]


def test_unreadable_json_in_a_group_is_refused_alone_and_the_others_answered(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    good = _bodies(6)
    bodies: list[str | bytes] = [good[0], UNREADABLE[0], good[1], good[2], UNREADABLE[1], *good[3:]]
    replies, _ = _hold_then_pile_up(trained.engine, client, monkeypatch, bodies)  # type: ignore[arg-type]
    assert all(len(r) == 1 for r in replies)
    for body, (reply,) in zip(bodies, replies, strict=True):
        if body in UNREADABLE:
            err = err_json(reply)
            assert (err.status, "not JSON" in err.error) == (422, True)
        else:
            expected = localize_one(trained.engine, wire.LocalizeQuery.model_validate_json(body))
            assert ok_json(reply) == expected.model_dump()


def test_a_query_that_fails_to_parse_on_a_bug_is_answered_500_alone(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = zenoh_node.read_localize

    def broken_on_marker(payload: bytes | None) -> wire.LocalizeQuery | wire.LocalizeBatch:
        if payload and b"MARKER" in payload:
            raise RuntimeError("a bug")
        return real(payload)

    monkeypatch.setattr(zenoh_node, "read_localize", broken_on_marker)
    good = _bodies(2)
    bodies = [good[0], json.dumps({"bearings": BEARINGS, "robot_id": "MARKER"}), good[1]]
    replies, _ = _hold_then_pile_up(trained.engine, client, monkeypatch, bodies)
    assert [len(r) for r in replies] == [1, 1, 1]
    assert (err_json(replies[1][0]).status, err_json(replies[1][0]).error) == (500, "internal error")
    assert ok_json(replies[0][0])["robot_id"] == "r0" and ok_json(replies[2][0])["robot_id"] == "r1"


def test_distance_refuses_unreadable_json_as_not_json(trained: Service, client: zenoh.Session) -> None:
    err = err_json(ask(client, wire.distance_key(), b'{"a": [' + b"1" * 5000 + b"]}"))
    assert (err.status, "not JSON" in err.error) == (422, True)


def test_a_localize_failure_answers_500_and_the_worker_goes_on(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    expected = localize_one(trained.engine, wire.LocalizeQuery(bearings=BEARINGS)).model_dump()
    real = trained.engine.localize_json

    def broken(*args: object) -> NoReturn:
        raise RuntimeError("a bug")

    monkeypatch.setattr(trained.engine, "localize_json", broken)
    err = err_json(ask(client, wire.localize_key(), json.dumps(GOOD)))
    assert (err.status, err.error) == (500, "internal error")  # no internals leak to the caller
    # a group: every query of it gets the 500
    calls: list[int] = []

    def broken_after_the_first(queries: list[wire.LocalizeQuery]) -> list[bytes | BearlocError]:
        calls.append(len(queries))
        return broken() if len(calls) > 1 else real(queries)

    monkeypatch.setattr(trained.engine, "localize_json", broken_after_the_first)
    replies, group_sizes = _hold_then_pile_up(trained.engine, client, monkeypatch, _bodies(3))
    assert group_sizes == [3]
    assert [(err_json(r).status, err_json(r).error) for (r,) in replies] == [(500, "internal error")] * 3
    monkeypatch.undo()
    assert ok_json(ask(client, wire.localize_key(), json.dumps(GOOD))) == expected


def test_an_engine_failure_answers_500_and_the_worker_goes_on(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = trained.engine.list_models

    def broken() -> wire.ModelList:
        raise RuntimeError("store unreachable")

    monkeypatch.setattr(trained.engine, "list_models", broken)
    err = err_json(ask(client, wire.models_key()))
    assert (err.status, err.error) == (500, "internal error")  # no internals leak to the caller
    monkeypatch.setattr(trained.engine, "list_models", real)
    assert wire.ModelList.model_validate(ok_json(ask(client, wire.models_key()))) == real()


def test_a_wildcard_get_gets_each_answer_on_its_queryables_own_key(trained: Service, client: zenoh.Session) -> None:
    """``get bearloc/*`` reaches every queryable; each answer names the queryable that sent it (not the wildcard),
    so the caller can tell the localize estimate from the model list (the distance queryable refuses the body)."""
    wildcard = wire.localize_key().rsplit("/", 1)[0] + "/*"
    replies = list(client.get(wildcard, payload=json.dumps(GOOD), timeout=DEADLINE_S))
    answers = {str(r.ok.key_expr): r.ok.payload.to_bytes() for r in replies if r.ok is not None}
    assert set(answers) == {wire.localize_key(), wire.models_key()}
    estimate = wire.Estimate.model_validate_json(answers[wire.localize_key()])
    assert estimate == localize_one(trained.engine, wire.LocalizeQuery(bearings=BEARINGS))
    assert sum(r.err is not None for r in replies) == 1  # distance: not a DistanceQuery
