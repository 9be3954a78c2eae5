"""Observations published on bearloc/robot/{id}/observation: stored, answered with estimates, bad ones dropped."""

from __future__ import annotations

import json

import pytest
import zenoh

from service import wire, zenoh_ingest

from .conftest import Service, connect, metric_value, recv, survey, wait_for

BLOCK = zenoh.CongestionControl.BLOCK


def _publisher(session: zenoh.Session, robot_id: str) -> zenoh.Publisher:
    """A reliable publisher that blocks rather than drops when the link is congested."""
    return session.declare_publisher(
        wire.observation_key(robot_id), congestion_control=BLOCK, reliability=zenoh.Reliability.RELIABLE
    )


def _estimates(session: zenoh.Session, robot_id: str) -> zenoh.Subscriber[zenoh.handlers.Handler[zenoh.Sample]]:
    return session.declare_subscriber(wire.estimate_key(robot_id), zenoh.handlers.FifoChannel(10_000))


def _bad_samples(svc: Service, reason: str) -> float:
    text = svc.engine.telemetry.render().decode()
    return metric_value(text, "bearloc_bad_samples_dropped_total", source="zenoh", reason=reason)


def test_published_observations_are_stored_and_answered(trained: Service, client: zenoh.Session) -> None:
    before = trained.store.count_observations()
    sub = _estimates(client, "r1")
    pub = _publisher(client, "r1")
    sent = survey(2, seed=7, robot_id="r1")
    for obs in sent:
        pub.put(obs.model_dump_json(exclude_none=True))
    got = [wire.Estimate.model_validate_json(recv(sub.handler, "an estimate").payload.to_bytes()) for _ in sent]
    assert [(e.robot_id, e.t) for e in got] == [("r1", o.t) for o in sent]
    assert all(1 <= e.cell <= 15 and e.model_version == trained.engine.list_models().active for e in got)
    assert trained.store.count_observations() == before + len(sent)
    robots = {r.robot_id: r for r in trained.engine.robots().robots}
    assert robots["r1"].n_observations == len(sent)
    text = trained.engine.telemetry.render().decode()
    assert metric_value(text, "bearloc_observations_ingested_total", source="zenoh") == len(sent)


def test_robot_id_may_come_from_the_key_and_a_batch_is_one_sample(trained: Service, client: zenoh.Session) -> None:
    sub = _estimates(client, "r2")
    batch = {"observations": [{"bearings": o.bearings, "t": o.t} for o in survey(1, seed=3)[:5]]}
    client.put(wire.observation_key("r2"), json.dumps(batch), congestion_control=BLOCK)
    got = [wire.Estimate.model_validate_json(recv(sub.handler, "an estimate").payload.to_bytes()) for _ in range(5)]
    assert [e.t for e in got] == [o["t"] for o in batch["observations"]]
    assert {e.robot_id for e in got} == {"r2"}


def test_without_a_model_observations_are_still_stored(service: Service) -> None:
    with connect(service.port) as session:
        for obs in survey(1, seed=2, robot_id="r3")[:4]:
            session.put(wire.observation_key("r3"), obs.model_dump_json(), congestion_control=BLOCK)
        wait_for(lambda: service.store.count_observations() == 4, "4 observations stored")


BAD_SAMPLES = [
    (b"\x00\xffnot json", "not_json"),
    (b"", "empty"),
    (json.dumps({"bearings": [0.1, 0.2]}).encode(), "wrong_length"),
    (json.dumps({"bearings": "north"}).encode(), "schema"),
    (json.dumps({"bearings": [0.1, 0.2, 0.3, 0.4], "robot_id": "someone-else"}).encode(), "robot_id_mismatch"),
    (json.dumps({"bearings": [0.1, 0.2, 0.3, 0.4], "cell": 99}).encode(), "bad_cell"),
    (b"[1, 2, 3]", "schema"),
    (b"x" * (wire.MAX_PAYLOAD_BYTES + 1), "too_large"),
    (b'{"observations": ' + b"[" * 50_000 + b"]" * 50_000 + b"}", "not_json"),  # nested past the recursion limit
    (b'{"bearings": [' + b"1" * 5000 + b", 1, 1, 1]}", "not_json"),  # an integer past the 4300-digit limit
    (json.dumps({"bearings": [0.1, 0.2, 0.3, 0.4], "position": {"x": 100, "y": 1}}).encode(), "bad_position"),
    (
        json.dumps({"bearings": [0.1, 0.2, 0.3, 0.4], "cell": 1, "position": {"x": 2.5, "y": 4.5}}).encode(),
        "label_mismatch",
    ),
]


def test_bad_samples_are_counted_and_valid_traffic_in_between_is_answered(
    trained: Service, client: zenoh.Session
) -> None:
    sub = _estimates(client, "r4")
    pub = _publisher(client, "r4")
    good = survey(1, seed=11, robot_id="r4")[: len(BAD_SAMPLES) + 1]
    before = trained.store.count_observations()
    pub.put(good[0].model_dump_json())
    for (payload, _reason), obs in zip(BAD_SAMPLES, good[1:], strict=True):
        pub.put(payload)
        pub.put(obs.model_dump_json())
    got = [wire.Estimate.model_validate_json(recv(sub.handler, "an estimate").payload.to_bytes()) for _ in good]
    assert [e.t for e in got] == [o.t for o in good]
    assert trained.store.count_observations() == before + len(good)
    expected: dict[str, int] = {}
    for _payload, reason in BAD_SAMPLES:
        expected[reason] = expected.get(reason, 0) + 1
    assert {reason: _bad_samples(trained, reason) for reason in expected} == expected


def test_a_failing_engine_call_does_not_kill_the_worker(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = trained.engine.observe_many
    calls = {"n": 0}

    def fail_once(*args: object, **kwargs: object) -> list[wire.Estimate | None]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("disk on fire")
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(trained.engine, "observe_many", fail_once)
    sub = _estimates(client, "r5")
    first, second = survey(1, seed=4, robot_id="r5")[:2]
    client.put(wire.observation_key("r5"), first.model_dump_json(), congestion_control=BLOCK)
    wait_for(lambda: _bad_samples(trained, "store_failed") == 1, "the failed batch counted")
    client.put(wire.observation_key("r5"), second.model_dump_json(), congestion_control=BLOCK)
    est = wire.Estimate.model_validate_json(recv(sub.handler, "an estimate after the failure").payload.to_bytes())
    assert est.t == second.t


def test_a_bad_observation_in_a_batch_is_dropped_alone_and_the_rest_stored(
    trained: Service, client: zenoh.Session
) -> None:
    sub = _estimates(client, "r6")
    good = [{"bearings": o.bearings, "t": o.t} for o in survey(1, seed=5)[:4]]
    items = [good[0], {"bearings": [0.1]}, good[1], {"bearings": good[2]["bearings"], "cell": 0}, good[2], good[3]]
    before = trained.store.count_observations()
    client.put(wire.observation_key("r6"), json.dumps({"observations": items}), congestion_control=BLOCK)
    got = [wire.Estimate.model_validate_json(recv(sub.handler, "an estimate").payload.to_bytes()) for _ in good]
    assert [e.t for e in got] == [o["t"] for o in good]
    wait_for(lambda: trained.store.count_observations() == before + len(good), "the four good ones stored")
    assert (_bad_samples(trained, "wrong_length"), _bad_samples(trained, "bad_cell")) == (1, 1)


def test_a_sample_that_fails_to_decode_on_a_bug_costs_only_itself(
    trained: Service, client: zenoh.Session, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = zenoh_ingest.decode_observations

    def broken_on_marker(key: str, payload: bytes | None, world: object) -> object:
        if payload and b"MARKER" in payload:
            raise RuntimeError("a bug")
        return real(key, payload, world)  # type: ignore[arg-type]

    monkeypatch.setattr(zenoh_ingest, "decode_observations", broken_on_marker)
    sub = _estimates(client, "r7")
    pub = _publisher(client, "r7")
    first, second = survey(1, seed=6, robot_id="r7")[:2]
    pub.put(first.model_dump_json())
    pub.put(json.dumps({"bearings": first.bearings, "MARKER": 1}))
    pub.put(second.model_dump_json())
    got = [wire.Estimate.model_validate_json(recv(sub.handler, "an estimate").payload.to_bytes()) for _ in range(2)]
    assert [e.t for e in got] == [first.t, second.t]
    assert _bad_samples(trained, "internal_error") == 1
