"""The geometric measure and robot-frame bearings over zenoh (real sessions on loopback, multicast off): queries in
either frame, refusals naming the field, robot-frame observations stored with their heading, bad ones dropped."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import zenoh

from service import wire
from service.core.angles import wrap
from service.core.world import paper_world
from tests.answers import localize_one

from .conftest import Service, ask, err_json, metric_value, ok_json, recv, wait_for

WORLD = paper_world()
BLOCK = zenoh.CongestionControl.BLOCK


def bearings_at(x: float, y: float, heading: float | None = None) -> list[float]:
    """The true bearings at ``(x, y)``: world frame, or robot frame seen with ``heading``."""
    b = WORLD.bearings([[x, y]])[0]
    return (b if heading is None else wrap(b - heading)).tolist()


def _drops(svc: Service, reason: str) -> float:
    text = svc.engine.telemetry.render().decode()
    return metric_value(text, "bearloc_bad_samples_dropped_total", source="zenoh", reason=reason)


def test_geometric_localize_over_zenoh(trained: Service, client: zenoh.Session) -> None:
    body = {"bearings": bearings_at(2.5, 0.5), "metric": "geometric", "robot_id": "g1"}
    got = wire.Estimate.model_validate(ok_json(ask(client, wire.localize_key(), json.dumps(body))))
    assert got == localize_one(trained.engine, wire.LocalizeQuery.model_validate(body))  # the one path
    assert got.metric == "geometric" and got.cell == 3 and not got.unknown
    assert got.probabilities is not None and sum(got.probabilities) == pytest.approx(1.0)
    assert got.position is not None and math.hypot(got.position.x - 2.5, got.position.y - 0.5) < 0.1
    cov = np.array(got.position_covariance)
    assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0) and got.heading is None


def test_a_robot_frame_query_over_zenoh_answers_the_heading(trained: Service, client: zenoh.Session) -> None:
    queries = [
        {"bearings": bearings_at(1.5, 2.5, 2.2), "frame": "robot", "metric": "geometric"},
        {"bearings": bearings_at(1.5, 2.5, 2.2), "frame": "robot", "metric": "mahalanobis"},
        {"bearings": bearings_at(1.5, 2.5, 2.2), "frame": "robot"},
    ]
    got = wire.EstimateBatch.model_validate(
        ok_json(ask(client, wire.localize_key(), json.dumps({"queries": queries})))
    ).estimates
    assert [e.cell for e in got] == [8, 8, 8]
    assert got[0].heading is not None and abs(float(wrap(got[0].heading - 2.2))) < 0.05
    assert got[0].heading_std is not None and got[1].heading is None
    active = trained.engine.list_models().models[-1]
    assert active.accuracy_robot[got[2].metric] == max(active.accuracy_robot.values())  # auto in the robot frame


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"bearings": [0.1, 0.2, 0.3, 0.4], "frame": "sideways"}, "frame"),
        ({"bearings": [0.1, 0.2, 0.3, 0.4], "metric": "sonar"}, "metric"),
        (
            {"queries": [{"bearings": [0.1, 0.2, 0.3, 0.4]}, {"bearings": [0.1, 0.2, 0.3, 0.4], "frame": 2}]},
            "queries.1.frame",
        ),
        ({"bearings": [0.1, 0.2, 0.3, 0.4], "heading": 0.3}, "heading"),  # a query has no heading to send
    ],
)
def test_bad_frames_get_reply_err_naming_the_field(client: zenoh.Session, body: dict[str, object], field: str) -> None:
    err = err_json(ask(client, wire.localize_key(), json.dumps(body)))
    assert err.status == 422 and err.field == field, err


def test_robot_frame_observations_are_stored_with_their_heading_and_bad_ones_dropped(
    trained: Service, client: zenoh.Session
) -> None:
    sub = client.declare_subscriber(wire.estimate_key("rf"), zenoh.handlers.FifoChannel(100))
    good = {"bearings": bearings_at(0.5, 4.5, -0.7), "frame": "robot", "heading": -0.7, "t": 1.0}
    good["position"] = {"x": 0.5, "y": 4.5}
    bad = [
        {**good, "frame": "world"},  # a heading without the robot frame
        {**good, "heading": 9.0},  # out of range
        {**good, "frame": "polar"},
    ]
    before = _drops(trained, "schema")
    for doc in [*bad, good]:
        client.put(wire.observation_key("rf"), json.dumps(doc), congestion_control=BLOCK)
    est = wire.Estimate.model_validate_json(recv(sub.handler, "the good one's estimate").payload.to_bytes())
    assert est.t == 1.0 and est.cell == 13  # answered in its own frame
    wait_for(lambda: _drops(trained, "schema") == before + len(bad), "each bad sample dropped and counted")
    (stored,) = trained.store.list_observations(robot_id="rf")
    assert (stored.frame, stored.heading, stored.cell) == ("robot", -0.7, 13)
